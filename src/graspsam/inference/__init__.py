"""graspsam.inference: prompt-driven inference on your images.

``GraspPredictor`` (set_image once, predict per prompt), ``GraspResult`` (mask, maps, ranked grasps,
plot / save / JSON / poses), robot poses (``grasps_to_poses``, ``CameraIntrinsics``), text prompts
through Grounding DINO (``GroundingDINO``), reranking by a grasp-outcome model on metric depth
(``GraspReranker``, ``cut_mask_at_depth_steps``), the detector protocol used by evaluation
(``build_detector``), and benchmarks. Names are imported on first use, so ``import graspsam.inference``
stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "GraspPredictor": "predictor",
    "PostprocessConfig": "postprocess",
    "NoImageError": "predictor",
    "ModelNotFoundError": "loading",
    "load_model": "loading",
    "GraspResult": "results",
    "GraspPose": "poses",
    "CameraIntrinsics": "poses",
    "grasps_to_poses": "poses",
    "GroundingDINO": "language",
    "NoObjectDetected": "language",
    "LanguageModelUnavailable": "language",
    "CATEGORY_AGNOSTIC_PROMPT": "language",
    "GraspReranker": "reranker",
    "cut_mask_at_depth_steps": "depth_cut",
    "GraspDetector": "detector",
    "GraspPrediction": "detector",
    "build_detector": "detector_registry",
    "list_detectors": "detector_registry",
    "register_detector": "detector_registry",
}

_ELSEWHERE = {"list_models": "graspsam.modeling.registry"}

__all__ = sorted([*_EXPORTS, *_ELSEWHERE])


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"graspsam.inference.{_EXPORTS[name]}"), name)
    if name in _ELSEWHERE:
        return getattr(importlib.import_module(_ELSEWHERE[name]), name)
    raise AttributeError(f"module 'graspsam.inference' has no attribute {name!r}")
