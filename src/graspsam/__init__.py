"""graspsam: prompt-driven robotic grasp detection with Segment Anything (GraspSAM, ICRA 2025).

    from graspsam import GraspPredictor, load_model

    predictor = GraspPredictor(load_model("graspsam_default"))
    predictor.set_image(rgb)
    result = predictor.predict(point_coords=[[x, y]], point_labels=[1], top_k=5)

Names are imported on first use, so ``import graspsam`` stays fast (no torch until a model is needed).
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "GraspPredictor": "graspsam.inference.predictor",
    "GraspResult": "graspsam.inference.results",
    "load_model": "graspsam.inference.loading",
    "list_models": "graspsam.modeling.registry",
    "model_info": "graspsam.modeling.registry",
    "Grasps": "graspsam.structures.grasps",
    "Prompt": "graspsam.structures.prompts",
}

__all__ = ["__version__", *sorted(_EXPORTS)]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'graspsam' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
