"""graspsam.evaluation"""
