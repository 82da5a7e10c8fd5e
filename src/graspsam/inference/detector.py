"""The one interface every grasp predictor implements, so evaluation plugs any of them in.

``graspsam eval`` (datasets) and ``graspsam sim-eval`` (physics) both drive a :class:`GraspDetector`:
GraspSAM, the two-stage baselines (SAM mask + GG-CNN / GR-ConvNet) and the ground-truth oracle.
Detectors are registered by name; ``build_detector`` also accepts a checkpoint path.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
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
        ``intrinsics`` (the 3 x 3 camera matrix) are given where the caller has them (``sim-eval``
        always does); a detector that needs them says so when they are missing."""
        ...


DetectorFactory = Callable[..., GraspDetector]
_DETECTORS: dict[str, DetectorFactory] = {}

# Options `graspsam eval` hands to every model it builds; a factory may have no use for some of them
# (GraspSAM brings its own SAM, the oracle needs none), but any other name is a mistake.
# ``postprocess`` names a decoding recipe ("default" or "paper"); detectors without grasp maps ignore it.
SHARED_OPTIONS = frozenset({"device", "sam_checkpoint", "sam_backbone", "postprocess"})


def check_shared_options(detector: str, options: dict[str, Any]) -> None:
    """Raise ``ValueError`` naming every option a factory does not take that is not a shared one."""
    unknown = sorted(set(options) - SHARED_OPTIONS)
    if unknown:
        raise ValueError(f"the {detector} detector has no option(s) {', '.join(unknown)}")


def register_detector(name: str) -> Callable[[DetectorFactory], DetectorFactory]:
    def wrap(factory: DetectorFactory) -> DetectorFactory:
        if name in _DETECTORS:
            raise ValueError(f"detector {name!r} is registered twice")
        _DETECTORS[name] = factory
        return factory

    return wrap


def list_detectors() -> list[str]:
    _import_builtin_detectors()
    return sorted(_DETECTORS)


def build_detector(spec: str, *, rerank: str | None = None, **kwargs: Any) -> GraspDetector:
    """A detector from a registered name (``oracle``, ``graspsam``, ...) or a checkpoint path.

    A path is handed to the factory that recognises it (GraspSAM checkpoints, baseline checkpoints).
    ``rerank`` (a grasp-outcome model name or file, e.g. ``grasp_outcome_default``) wraps any detector
    in a :class:`graspsam.inference.reranker.RerankedDetector`.
    """
    if rerank is not None:
        from graspsam.inference.reranker import GraspReranker, RerankedDetector

        return RerankedDetector(build_detector(spec, **kwargs),
                                GraspReranker(rerank, device=kwargs.get("device") or "cpu"))
    _import_builtin_detectors()
    if spec in _DETECTORS:
        return _DETECTORS[spec](**kwargs)
    path = Path(spec)
    if path.exists():
        for factory in _CHECKPOINT_LOADERS:
            detector = factory(path, **kwargs)
            if detector is not None:
                return detector
        raise ValueError(f"{path} is not a checkpoint any detector can load")
    known = ", ".join(sorted(_DETECTORS))
    raise ValueError(f"unknown detector {spec!r}; known: {known}, or a checkpoint path")


# Factories that take a path and return a detector, or None when the file is not theirs.
_CHECKPOINT_LOADERS: list[Callable[..., GraspDetector | None]] = []


def register_checkpoint_loader(factory: Callable[..., GraspDetector | None]) -> Callable[..., Any]:
    _CHECKPOINT_LOADERS.append(factory)
    return factory


def _import_builtin_detectors() -> None:
    # Importing these modules registers their detectors; kept lazy so importing the protocol is cheap.
    import importlib

    for module in (
        "graspsam.inference.oracle",
        "graspsam.inference.graspsam_detector",
        "graspsam.training.baselines.detectors",
    ):
        importlib.import_module(module)
