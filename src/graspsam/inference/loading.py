"""``load_model``: any GraspSAM from a name or a path, for :class:`~graspsam.inference.GraspPredictor`.

Names resolve through the one registry, :mod:`graspsam.modeling.registry` (bundled models, then
architectures); paths are a ``save_graspsam`` checkpoint or a ``graspsam export`` folder.
"""

from __future__ import annotations

from pathlib import Path

import torch

from graspsam.export.onnx import OnnxGraspModel, is_onnx_export
from graspsam.modeling.registry import DEFAULT_MODEL, create_model, list_models, weights_dir
from graspsam.modeling.serialization import load_graspsam

__all__ = ["ModelNotFoundError", "load_model"]


class ModelNotFoundError(ValueError):
    """A model name that is neither a checkpoint path, a bundled model nor a registered architecture."""


def load_model(
    spec: str | Path, device: str | torch.device | None = None, *, sam_checkpoint: str | Path | None = None
) -> torch.nn.Module:
    """A GraspSAM from a checkpoint path (``save_graspsam`` output), a bundled model or a registry name.

    Resolution order: an existing path (a checkpoint, or a ``graspsam export`` folder, which gives a
    ``graspsam.export.OnnxGraspModel``); a model shipped in ``graspsam/weights/`` (``graspsam_default``);
    a registered configuration (``list_graspsam_models()``: random weights, fine for timing and tests).
    ``sam_checkpoint`` is the official SAM file a trainable-only checkpoint was trained on (or, for a
    registered name, the SAM weights to start from).
    """
    path = Path(spec)
    if path.exists():
        if is_onnx_export(path):  # a `graspsam export` folder: onnxruntime behind the same interface
            if sam_checkpoint is not None:
                raise ValueError(f"{path} is an ONNX export, complete in itself: it takes no sam_checkpoint")
            return OnnxGraspModel(path).to(device)  # .to: a CPU no-op, any other device refused
        model = load_graspsam(path, sam_checkpoint)
    else:
        name = str(spec)
        if any(sep in name for sep in ("/", "\\")) or path.suffix in (".safetensors", ".pt", ".pth"):
            raise ModelNotFoundError(f"model checkpoint {name!r} does not exist")
        if name not in list_models():
            if name == DEFAULT_MODEL:
                raise ModelNotFoundError(
                    f"the bundled model {DEFAULT_MODEL!r} is missing from this installation (expected "
                    f"under {weights_dir()}); pass a checkpoint path or a registered name with --model / "
                    "model=, e.g. graspsam_tiny_rein"
                )
            raise ModelNotFoundError(f"unknown model {name!r}: not a file, and not one of {list_models()}")
        model = create_model(name, None if sam_checkpoint is None else str(sam_checkpoint))
    if device is not None:
        model.to(device)
    return model.eval()
