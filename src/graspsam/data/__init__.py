"""graspsam.data"""
