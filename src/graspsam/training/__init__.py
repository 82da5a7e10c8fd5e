"""graspsam.training: config, losses, the Lightning module / data module and ``train`` (GraspSAM and the
two-stage baselines, whose networks are in :mod:`graspsam.modeling.baselines`).

Attributes are imported on first use, so ``import graspsam.training`` does not pull in Lightning.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_EXPORTS = {
    "TrainConfig": "graspsam.training.config",
    "load_config": "graspsam.training.config",
    "apply_overrides": "graspsam.training.config",
    "GraspLoss": "graspsam.training.losses",
    "GraspModule": "graspsam.training.module",
    "build_model": "graspsam.training.module",
    "GraspDataModule": "graspsam.training.datamodule",
    "train": "graspsam.training.engine",
    "export_checkpoint": "graspsam.training.engine",
    "load_training_checkpoint": "graspsam.training.engine",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'graspsam.training' has no attribute {name!r}")
