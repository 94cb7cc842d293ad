"""teleassist.scenarios"""
