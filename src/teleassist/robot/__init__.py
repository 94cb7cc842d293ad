"""teleassist.robot"""
