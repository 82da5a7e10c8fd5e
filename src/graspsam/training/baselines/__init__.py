"""The paper's baselines, GG-CNN and GR-ConvNet, re-implemented from their published architectures."""

from graspsam.training.baselines.ggcnn import GGCNN
from graspsam.training.baselines.grconvnet import GRConvNet

__all__ = ["GGCNN", "GRConvNet"]
