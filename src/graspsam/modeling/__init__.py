"""graspsam.modeling"""
