"""teleassist.learn"""
