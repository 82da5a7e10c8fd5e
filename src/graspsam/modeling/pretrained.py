"""Models that ship inside the package: ``graspsam_default`` and how a name resolves to its files.

The bundled files live in ``graspsam/weights/`` (package data, installed with the wheel):

* ``graspsam_default.safetensors`` — a self-contained GraspSAM (frozen SAM + decoder, float32); its
  safetensors header carries the model config, so it loads with nothing else and no network;
* ``config.json`` — the same header, readable; ``MODEL_CARD.md`` — data, recipe, results, limits.

It was trained on simulated scenes only (``docs/default_model.md``, ``scripts/default_model.py``).
``load_pretrained()`` is what ``graspsam demo`` / ``graspsam predict`` reach through
``graspsam.inference.predictor.load_model("graspsam_default")``.
"""

from __future__ import annotations

from pathlib import Path

import torch

from .weights import CheckpointError

__all__ = ["DEFAULT_MODEL", "bundled_path", "list_pretrained", "load_pretrained", "model_card", "weights_dir"]

DEFAULT_MODEL = "graspsam_default"


def weights_dir() -> Path:
    """The package's ``weights/`` folder (it may be absent in a source tree without trained weights)."""
    return Path(__file__).resolve().parents[1] / "weights"


def list_pretrained() -> list[str]:
    """Names of the bundled models found in :func:`weights_dir`."""
    root = weights_dir()
    return sorted(p.stem for p in root.glob("*.safetensors")) if root.is_dir() else []


def bundled_path(name: str = DEFAULT_MODEL) -> Path:
    """The weights file of bundled model ``name``; a clear error when it is not installed."""
    path = weights_dir() / f"{name}.safetensors"
    if not path.is_file():
        have = list_pretrained()
        raise CheckpointError(
            f"bundled model {name!r} not found at {path}; bundled here: {have or 'none'}. "
            "Rebuild it with `python scripts/default_model.py bundle` after the recipe's stages, "
            "or pass a checkpoint folder you trained with `graspsam train`"
        )
    return path


def load_pretrained(name: str = DEFAULT_MODEL, device: str | torch.device = "cpu") -> torch.nn.Module:
    """The bundled GraspSAM ``name`` in eval mode (offline: nothing is downloaded)."""
    from .serialization import load_graspsam

    return load_graspsam(bundled_path(name), map_location=device).eval()


def model_card() -> str:
    """The text of ``weights/MODEL_CARD.md``."""
    path = weights_dir() / "MODEL_CARD.md"
    if not path.is_file():
        raise CheckpointError(f"no model card at {path}")
    return path.read_text()
