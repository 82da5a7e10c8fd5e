"""graspsam.training"""
