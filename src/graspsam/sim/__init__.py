"""graspsam.sim"""
