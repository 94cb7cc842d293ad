"""teleassist.sim"""
