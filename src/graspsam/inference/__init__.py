"""graspsam.inference"""
