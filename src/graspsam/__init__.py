"""graspsam: prompt-driven robotic grasp detection with Segment Anything (GraspSAM, ICRA 2025)."""

__version__ = "0.1.0"

__all__ = ["__version__"]
