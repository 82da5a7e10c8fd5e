"""Switch for the numerically equivalent fast paths of the SAM modules (on by default).

The fast paths (Conv+BatchNorm folding in frozen TinyViT, fused attention kernels and, for few keys,
plain matmul / softmax attention, channels-last token/map hand-overs, the G.S. block's last
refinement conv folded into the token vectors, ConvT + GELU fused, the grasp header as products, the
dense positional encoding cached at inference) compute the same function as the plain code up to
float32 rounding (~1e-6 relative). The plain code is kept
behind this switch as the reference: the equivalence tests and ``benchmarks/model_speed.py`` compare
both in one process. ``GRASPSAM_FAST_PATHS=0`` turns them off for a whole run (e.g. to rule them out
when chasing a numerical difference).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["fast_paths", "fast_paths_enabled", "set_fast_paths"]

_enabled = os.environ.get("GRASPSAM_FAST_PATHS", "1").strip().lower() not in ("0", "false", "no", "off")


def fast_paths_enabled() -> bool:
    return _enabled


def set_fast_paths(enabled: bool) -> None:
    """Turn the fast paths on or off for the whole process."""
    global _enabled
    _enabled = bool(enabled)


@contextmanager
def fast_paths(enabled: bool) -> Iterator[None]:
    """``with fast_paths(False): ...`` runs the plain reference code inside the block."""
    previous = _enabled
    set_fast_paths(enabled)
    try:
        yield
    finally:
        set_fast_paths(previous)
