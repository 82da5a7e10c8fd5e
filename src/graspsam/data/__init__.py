"""graspsam.data: the benchmark datasets, their Base/New splits, transforms and prompt sampling.

``build_dataset('jacquard', root, split='base')`` gives a ``torch.utils.data.Dataset`` of sample
dicts (see :mod:`graspsam.data.base`); :class:`GraspSampleTransform` turns them into model tensors.
"""

from graspsam.data.base import GraspDataset, SampleRecord
from graspsam.data.errors import DatasetError
from graspsam.data.prompts import PROMPT_MODES, PromptSampler
from graspsam.data.registry import build_dataset, list_formats, register_format
from graspsam.data.splits import SPLIT_NAMES
from graspsam.data.transforms import (
    GraspSampleTransform,
    TransformedDataset,
    collate_grasp_batch,
    resize_sample,
)

__all__ = [
    "PROMPT_MODES",
    "SPLIT_NAMES",
    "DatasetError",
    "GraspDataset",
    "GraspSampleTransform",
    "PromptSampler",
    "SampleRecord",
    "TransformedDataset",
    "build_dataset",
    "collate_grasp_batch",
    "list_formats",
    "register_format",
    "resize_sample",
]
