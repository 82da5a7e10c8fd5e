"""GraspSAM behind the :class:`~graspsam.inference.detector.GraspDetector` protocol.

Registers the ``graspsam`` detector (``build_detector("graspsam", model="graspsam_default")``) and a
checkpoint loader, so ``build_detector("runs/x/checkpoint")`` on a folder or ``model.safetensors``
written by ``save_graspsam`` gives a GraspSAM detector. ``graspsam eval`` and ``graspsam sim eval``
use it through that registry. The image is encoded once per ``predict`` call and all its prompts
are decoded in one batched call.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from graspsam.inference.detector import (
    GraspPrediction,
    GroundTruth,
    check_shared_options,
)
from graspsam.inference.language import GroundingDINO
from graspsam.inference.loading import load_model
from graspsam.inference.postprocess import PostprocessConfig
from graspsam.inference.predictor import GraspPredictor
from graspsam.modeling.registry import DEFAULT_MODEL
from graspsam.structures.prompts import Prompt


class GraspSAMDetector:
    """Adapter: a :class:`GraspPredictor` answering ``GraspDetector.predict``."""

    def __init__(self, predictor: GraspPredictor, name: str = "graspsam") -> None:
        self.predictor = predictor
        self.name = name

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
        # ground_truth is never looked at: it exists for the oracle only.
        if not prompts:
            return []
        self.predictor.set_image(image, depth=depth)
        results = self.predictor.predict_batch(list(prompts), top_k=top_k)
        return [GraspPrediction(grasps=r.grasps, mask=r.mask, timings=dict(r.timings)) for r in results]


def is_graspsam_checkpoint(path: str | Path) -> bool:
    """True for a folder with a GraspSAM ``config.json``, a safetensors file with a GraspSAM header, or
    an ONNX export folder (``graspsam export``)."""
    from graspsam.export.onnx import is_onnx_export

    path = Path(path)
    try:
        if is_onnx_export(path):
            return True
        if path.is_dir():
            config = path / "config.json"
            if not config.is_file():
                return False
            header = json.loads(config.read_text())
            return isinstance(header, dict) and header.get("format") == "graspsam"
    except (OSError, ValueError):
        return False
    if path.suffix == ".safetensors" and path.is_file():
        from graspsam.modeling.weights import read_safetensors_metadata

        # A damaged or truncated file is an error that says so (a CheckpointError, a ValueError),
        # not "no detector can load it".
        return "graspsam" in read_safetensors_metadata(path)
    return False


def build_graspsam_detector(
    model: str | Path = DEFAULT_MODEL,
    *,
    device: str | None = None,
    sam_checkpoint: str | Path | None = None,
    precision: str = "float32",
    mask_gate: bool = False,
    tta: bool = False,
    zoom: float | None = None,
    zoom_min_side: int = 64,
    zoom_max_side: float | None = None,
    postprocess: PostprocessConfig | Mapping[str, Any] | str | None = None,
    grounding_model: str | Path | None = None,
    box_threshold: float = 0.35,
    **shared: Any,
) -> GraspSAMDetector:
    """A GraspSAM detector from a registered model name or a checkpoint path.

    ``grounding_model`` (a Grounding DINO folder or hub id) serves text prompts; without it the
    default weights are loaded on the first text prompt (a clear error when they are not available).
    """
    check_shared_options("graspsam", shared)
    text_detector = None
    if grounding_model is not None:

        text_detector = GroundingDINO(grounding_model, box_threshold=box_threshold, device=device or "cpu")
    predictor = GraspPredictor(
        load_model(model, device=device, sam_checkpoint=sam_checkpoint),
        device=device,
        precision=precision,
        mask_gate=mask_gate,
        tta=tta,
        zoom=zoom,
        zoom_min_side=zoom_min_side,
        zoom_max_side=zoom_max_side,
        postprocess=postprocess,
        text_detector=text_detector,
    )
    return GraspSAMDetector(predictor, name=f"graspsam[{Path(str(model)).name}]" + ("+tta" if tta else ""))


def load_graspsam_detector(path: Path, **kwargs: Any) -> GraspSAMDetector | None:
    if not is_graspsam_checkpoint(path):
        return None
    kwargs.pop("model", None)
    return build_graspsam_detector(path, **kwargs)
