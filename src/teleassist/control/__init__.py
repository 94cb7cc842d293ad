"""teleassist.control"""
