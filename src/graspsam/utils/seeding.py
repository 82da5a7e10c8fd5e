"""One place to seed every random generator the package uses."""

from __future__ import annotations

import random

import numpy as np
import torch


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (CPU and CUDA) generators."""
    random.seed(seed)
    # Third-party code may still draw from NumPy's legacy global generator.
    np.random.seed(seed % (2**32))  # noqa: NPY002
    torch.manual_seed(seed)


def rng(seed: int | None) -> np.random.Generator:
    """A NumPy generator; every random choice in evaluation and data generation should draw from one."""
    return np.random.default_rng(seed)
