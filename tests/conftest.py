"""Shared fixtures. ``shared_dir`` points at the reference material beside the checkout."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

# The tests run tiny tensors, where OpenMP synchronisation costs more than a second thread gains
# (measured ~30x slower steps with two threads on a loaded 2-core machine).
torch.set_num_threads(1)

_SHARED = Path(os.environ.get("GRASPSAM_SHARED", Path(__file__).resolve().parents[2] / "shared"))


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The ``../shared`` folder, or skip: the reference files are not part of this repository."""
    if not (_SHARED / "reference").is_dir():
        pytest.skip(f"reference material not found at {_SHARED} (set GRASPSAM_SHARED)")
    return _SHARED


@pytest.fixture(scope="session")
def reference_dir(shared_dir: Path) -> Path:
    return shared_dir / "reference"
