"""graspsam.data: the benchmark datasets, their Base/New splits, transforms and prompt sampling.

``build_dataset('jacquard', root, split='base')`` gives a ``torch.utils.data.Dataset`` of sample
dicts (see :mod:`graspsam.data.base`); :class:`GraspSampleTransform` turns them into model tensors.
Names are imported on first use, so ``import graspsam.data.errors`` does not pull in torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "GraspDataset": "base",
    "SampleRecord": "base",
    "DatasetError": "errors",
    "PROMPT_MODES": "prompts",
    "PromptSampler": "prompts",
    "build_dataset": "registry",
    "list_formats": "registry",
    "register_format": "registry",
    "SPLIT_NAMES": "splits",
    "GraspSampleTransform": "transforms",
    "TransformedDataset": "transforms",
    "collate_grasp_batch": "transforms",
    "resize_sample": "transforms",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"graspsam.data.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'graspsam.data' has no attribute {name!r}")
