"""The one interface every grasp predictor implements, so evaluation plugs any of them in.

``graspsam eval`` (datasets) and ``graspsam sim eval`` (physics) both drive a :class:`GraspDetector`:
GraspSAM, the two-stage baselines (SAM mask + GG-CNN / GR-ConvNet) and the ground-truth oracle.
:mod:`graspsam.inference.detector_registry` builds them by name or from a checkpoint path.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from graspsam.structures.grasps import Grasps
from graspsam.structures.prompts import Prompt


@dataclass
class GroundTruth:
    """What an oracle may look at for one prompted object (never given to a real model)."""

    mask: np.ndarray  # (H, W) bool, the prompted object
    grasps: Grasps  # positive grasps of that object, image pixels


@dataclass
class GraspPrediction:
    """A detector's answer for one prompt, in original image pixels."""

    grasps: Grasps  # ranked by quality, best first
    mask: np.ndarray | None = None  # (H, W) bool: the object the detector grasps
    timings: dict[str, float] = field(default_factory=dict)  # milliseconds


@runtime_checkable
class GraspDetector(Protocol):
    name: str

    def predict(
        self,
        image: np.ndarray,
        prompts: list[Prompt],
        *,
        depth: np.ndarray | None = None,
        intrinsics: np.ndarray | None = None,
        ground_truth: list[GroundTruth] | None = None,
        top_k: int = 1,
    ) -> list[GraspPrediction]:
        """One :class:`GraspPrediction` per prompt. ``image`` is HWC uint8 RGB; ``depth`` (metres) and
        ``intrinsics`` (the 3 x 3 camera matrix) are given where the caller has them (``sim eval``
        always does); a detector that needs them says so when they are missing."""
        ...


# Options `graspsam eval` hands to every model it builds; a factory may have no use for some of them
# (GraspSAM brings its own SAM, the oracle needs none), but any other name is a mistake.
# ``postprocess`` names a decoding recipe ("default" or "paper"); detectors without grasp maps ignore it.
SHARED_OPTIONS = frozenset({"device", "sam_checkpoint", "sam_backbone", "postprocess"})


def check_shared_options(detector: str, options: dict[str, Any]) -> None:
    """Raise ``ValueError`` naming every option a factory does not take that is not a shared one."""
    unknown = sorted(set(options) - SHARED_OPTIONS)
    if unknown:
        raise ValueError(f"the {detector} detector has no option(s) {', '.join(unknown)}")
