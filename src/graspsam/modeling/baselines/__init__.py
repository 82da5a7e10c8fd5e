"""The paper's baselines, GG-CNN and GR-ConvNet, re-implemented from their published architectures."""

from .ggcnn import GGCNN
from .grconvnet import GRConvNet
from .net import (
    BASELINE_INPUT_SIZE,
    MAP_FIELDS,
    BaselineGraspModel,
    MapOutput,
    baseline_input,
    load_baseline_net,
    modality_channels,
    resize_square,
)

__all__ = [
    "BASELINE_INPUT_SIZE",
    "GGCNN",
    "MAP_FIELDS",
    "BaselineGraspModel",
    "GRConvNet",
    "MapOutput",
    "baseline_input",
    "load_baseline_net",
    "modality_channels",
    "resize_square",
]
