"""graspsam.structures"""
