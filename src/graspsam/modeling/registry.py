"""Every model by name, the way timm's registry works: a name gives its architecture (a
:class:`GraspSAMConfig`), its weights (bundled in the package, or none: random initialisation) and its
preprocessing (input size and resize mode of its SAM family).

* Architectures: ``graspsam_<backbone>_<adapter>`` (``list_graspsam_models()``), e.g.
  ``graspsam_efficient_sam_vitt_rein``, the paper's main model, and ``graspsam_tiny_*`` for tests;
  :func:`build_graspsam` builds one (random decoder; the SAM from ``sam_checkpoint``).
* Bundled models: files in ``graspsam/weights/`` (package data): ``graspsam_default`` (a
  self-contained GraspSAM trained on simulated scenes, ``docs/default_model.md``) with its
  ``MODEL_CARD.md``. Nothing is downloaded.

:func:`list_models` gives both, bundled first; :func:`model_info` says what a name is;
``graspsam.inference.load_model`` loads any of them, or a checkpoint path.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .adapters import ADAPTER_KINDS
from .backbones import get_backbone
from .graspsam import GraspSAM, GraspSAMConfig, build_graspsam_from_config
from .serialization import load_graspsam, read_config
from .weights import CheckpointError

__all__ = [
    "DEFAULT_MODEL",
    "ModelInfo",
    "build_graspsam",
    "bundled_model_path",
    "create_model",
    "get_graspsam_config",
    "list_graspsam_models",
    "list_models",
    "model_card",
    "model_info",
    "register_graspsam_config",
    "weights_dir",
]

DEFAULT_MODEL = "graspsam_default"

_REGISTRY: dict[str, GraspSAMConfig] = {}

# Middle width of the early-feature upsamplers: 128 for TinyViT and ViT-t, 256 for ViT-s. The
# official code picks 128 for EfficientSAM ViT-t by a substring accident ('vit_t' in 'eff_vit_t');
# kept, because the paper's trainable-parameter figures were measured with it.
_BACKBONES = {
    "mobile_sam": {"fusion_dim": 128},
    "efficient_sam_vitt": {"fusion_dim": 128},
    "efficient_sam_vits": {"fusion_dim": 256},
    "mobile_sam_sim": {"fusion_dim": 64},  # the bundled graspsam_default (docs/default_model.md)
}
TINY_BACKBONE = "efficient_sam_tiny"


def register_graspsam_config(name: str, config: GraspSAMConfig, *, overwrite: bool = False) -> None:
    """Register a named configuration for :func:`build_graspsam`."""
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"GraspSAM configuration {name!r} is already registered")
    _REGISTRY[name] = config.replace(name=name)


def list_graspsam_models(include_tiny: bool = True) -> list[str]:
    names = sorted(_REGISTRY)
    return names if include_tiny else [n for n in names if not n.startswith("graspsam_tiny_")]


def get_graspsam_config(name: str) -> GraspSAMConfig:
    try:
        return copy.deepcopy(_REGISTRY[name])
    except KeyError:
        raise ValueError(f"unknown GraspSAM model {name!r}; registered: {list_graspsam_models()}") from None


for _backbone, _extra in _BACKBONES.items():
    for _adapter in ADAPTER_KINDS:
        register_graspsam_config(
            f"graspsam_{_backbone}_{_adapter}", GraspSAMConfig(backbone=_backbone, adapter=_adapter, **_extra)
        )
for _adapter in ADAPTER_KINDS:
    # Small everything: seconds on a CPU, for tests and examples (random weights only).
    register_graspsam_config(
        f"graspsam_tiny_{_adapter}",
        GraspSAMConfig(backbone=TINY_BACKBONE, adapter=_adapter, fusion_dim=16, rein_tokens=8, rein_rank=4),
    )


def build_graspsam(
    name: str, sam_checkpoint: str | Path | None = None, *, seed: int = 0, **overrides: Any
) -> GraspSAM:
    """Build a registered GraspSAM (``list_graspsam_models()``), overriding config fields by keyword.

    ``sam_checkpoint`` initialises the frozen SAM: ``None`` = random (seeded; tests, FLOP counting),
    ``"pretrained"`` = the official file from the weights cache (downloaded if missing), or a path
    to a local MobileSAM / EfficientSAM checkpoint.
    """
    config = get_graspsam_config(name)
    if overrides:
        config = config.replace(**overrides)
    return build_graspsam_from_config(config, sam_checkpoint, seed=seed)


# -- bundled weights --------------------------------------------------------------------------
def weights_dir() -> Path:
    """The package's ``weights/`` folder (absent in a source tree without trained weights)."""
    return Path(__file__).resolve().parents[1] / "weights"


def bundled_model_path(name: str) -> Path | None:
    """``weights/<name>.safetensors`` (or a ``save_graspsam`` folder ``weights/<name>``), if shipped."""
    root = weights_dir()
    for candidate in (root / name, root / f"{name}.safetensors"):
        if candidate.is_file() or (candidate.is_dir() and (candidate / "config.json").is_file()):
            return candidate
    return None


def _bundled_names() -> list[str]:
    root = weights_dir()
    if not root.is_dir():
        return []
    return sorted(
        p.name.removesuffix(".safetensors")
        for p in root.iterdir()
        if (p.is_dir() and (p / "config.json").is_file()) or p.suffix == ".safetensors"
    )


def list_models() -> list[str]:
    """Every name :func:`create_model` takes: bundled models first, then the architectures."""
    bundled = _bundled_names()
    return bundled + [n for n in list_graspsam_models() if n not in bundled]


@dataclass(frozen=True)
class ModelInfo:
    """What a registered name is: architecture, weights and preprocessing."""

    name: str
    config: GraspSAMConfig
    weights: Path | None  # None: random initialisation (an architecture without trained weights)
    img_size: int  # the SAM's square input
    resize: str  # "longest_side_pad" (MobileSAM family) or "stretch" (EfficientSAM family)


def _resize_mode(backbone: str) -> str:
    return "longest_side_pad" if get_backbone(backbone).family == "mobile_sam" else "stretch"


def model_info(name: str) -> ModelInfo:
    """:class:`ModelInfo` of a bundled model or an architecture; ``ValueError`` naming the known ones."""
    path = bundled_model_path(name)
    if path is not None:
        config = read_config(path)
    elif name in _REGISTRY:
        config, path = get_graspsam_config(name), None
    else:
        raise ValueError(f"unknown model {name!r}; registered: {list_models()}")
    img_size = config.img_size or int(config.sam_overrides.get(
        "img_size", get_backbone(config.backbone).defaults.get("img_size", 1024)))
    return ModelInfo(name, config, path, img_size, _resize_mode(config.backbone))


def create_model(name: str, sam_checkpoint: str | Path | None = None, **overrides: Any) -> GraspSAM:
    """The model ``name`` in eval mode: a bundled one with its trained weights, or an architecture
    (random decoder; ``sam_checkpoint`` initialises its SAM). ``overrides`` apply to architectures."""
    path = bundled_model_path(name)
    if path is not None:
        if overrides:
            raise ValueError(f"{name} is a trained model; its configuration cannot be overridden")
        return load_graspsam(path, sam_checkpoint).eval()
    if name not in _REGISTRY:
        if name == DEFAULT_MODEL:
            raise CheckpointError(
                f"the bundled model {DEFAULT_MODEL!r} is missing from this installation (expected "
                f"under {weights_dir()}); rebuild it with `python scripts/default_model.py bundle` or "
                "pass a checkpoint path or a registered name, e.g. graspsam_tiny_rein"
            )
        raise ValueError(f"unknown model {name!r}; registered: {list_models()}")
    return build_graspsam(name, sam_checkpoint, **overrides).eval()


def model_card(name: str = DEFAULT_MODEL) -> str:
    """The text of the bundled model card (``weights/MODEL_CARD.md``)."""
    path = weights_dir() / "MODEL_CARD.md"
    if bundled_model_path(name) is None or not path.is_file():
        raise CheckpointError(f"no model card for {name!r} at {path}")
    return path.read_text()
