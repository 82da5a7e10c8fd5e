"""Detectors by name: ``build_detector("oracle")``, ``build_detector("graspsam", model=...)``, a trained
baseline's folder, or a GraspSAM checkpoint path, each optionally reranked by a grasp-outcome model.

Built in: ``oracle`` (:mod:`.oracle`), ``graspsam`` (:mod:`.graspsam_detector`), ``ggcnn`` and
``grconvnet`` (two-stage, :mod:`.baselines`). :func:`register_detector` adds a detector of your own
under a new name, for ``graspsam eval`` and ``graspsam sim eval``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from graspsam.inference.baselines import (
    build_ggcnn_detector,
    build_grconvnet_detector,
    load_baseline_detector,
)
from graspsam.inference.detector import GraspDetector
from graspsam.inference.graspsam_detector import build_graspsam_detector, load_graspsam_detector
from graspsam.inference.oracle import build_oracle
from graspsam.inference.reranker import GraspReranker, RerankedDetector
from graspsam.modeling.registry import list_models

__all__ = ["build_detector", "list_detectors", "register_detector"]

DetectorFactory = Callable[..., GraspDetector]

_DETECTORS: dict[str, DetectorFactory] = {
    "oracle": build_oracle,
    "graspsam": build_graspsam_detector,
    "ggcnn": build_ggcnn_detector,
    "grconvnet": build_grconvnet_detector,
}

# Factories that take a path and return a detector, or None when the folder is not theirs.
_CHECKPOINT_LOADERS: list[Callable[..., GraspDetector | None]] = [
    load_graspsam_detector,
    load_baseline_detector,
]


def register_detector(name: str) -> Callable[[DetectorFactory], DetectorFactory]:
    """Decorator: ``@register_detector("mine")`` on a factory ``(**options) -> GraspDetector``."""

    def wrap(factory: DetectorFactory) -> DetectorFactory:
        if name in _DETECTORS:
            raise ValueError(f"detector {name!r} is registered twice")
        _DETECTORS[name] = factory
        return factory

    return wrap


def list_detectors() -> list[str]:
    return sorted(_DETECTORS)


def build_detector(spec: str, *, rerank: str | None = None, **kwargs: Any) -> GraspDetector:
    """A detector from a registered name (``oracle``, ``graspsam``, ...), a registered GraspSAM model
    (``graspsam_default``: the ``graspsam`` detector on that model) or a checkpoint path.

    A path is handed to the loader that recognises it (GraspSAM checkpoints, baseline checkpoints).
    ``rerank`` (a grasp-outcome model name or file, e.g. ``grasp_outcome_default``) wraps the detector
    in a :class:`~graspsam.inference.reranker.RerankedDetector`.
    """
    if rerank is not None:
        return RerankedDetector(build_detector(spec, **kwargs),
                                GraspReranker(rerank, device=kwargs.get("device") or "cpu"))
    if spec in _DETECTORS:
        return _DETECTORS[spec](**kwargs)
    if spec in list_models():  # a registered GraspSAM model, e.g. graspsam_default
        return build_graspsam_detector(spec, **kwargs)
    path = Path(spec)
    if path.exists():
        for loader in _CHECKPOINT_LOADERS:
            detector = loader(path, **kwargs)
            if detector is not None:
                return detector
        raise ValueError(f"{path} is not a checkpoint any detector can load")
    known = ", ".join(sorted(_DETECTORS))
    raise ValueError(f"unknown detector {spec!r}; known: {known}, a registered model "
                     f"(graspsam.list_models()) or a checkpoint path")
