"""teleassist.viz"""
