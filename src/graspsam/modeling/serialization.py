"""Saving and loading GraspSAM models: a folder with ``config.json`` + ``model.safetensors``.

Two kinds of file:

* **trainable** (default): only what training changed (``adapter.*``, ``decoder.*``). The frozen
  SAM part is rebuilt from the official MobileSAM / EfficientSAM checkpoint at load time; a
  fingerprint (SHA-256 over the frozen SAM tensors) is stored so a different SAM file is refused.
* **full** (``self_contained=True``): every tensor, SAM included; needs nothing else to load.

The safetensors header also carries the config, so ``model.safetensors`` alone can be loaded.
Nothing is unpickled.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from .graspsam import GraspSAM, GraspSAMConfig, build_graspsam_from_config
from .weights import CheckpointError, read_safetensors_metadata  # one error type for every checkpoint problem

__all__ = [
    "CONFIG_NAME",
    "WEIGHTS_NAME",
    "CheckpointError",
    "load_graspsam",
    "sam_fingerprint",
    "save_graspsam",
]

FORMAT = "graspsam"
FORMAT_VERSION = 1
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
SAM_PREFIX = "sam."


def sam_fingerprint(model: GraspSAM) -> str:
    """SHA-256 over the names, dtypes, shapes and bytes of the frozen SAM tensors."""
    h = hashlib.sha256()
    for name, tensor in sorted(model.sam.state_dict().items()):
        t = tensor.detach().cpu().contiguous().reshape(-1)  # 1-d: 0-d tensors cannot be viewed as bytes
        h.update(f"{name}|{t.dtype}|{tuple(tensor.shape)}\n".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def save_graspsam(
    model: GraspSAM, path: str | Path, *, self_contained: bool = False, extra: dict[str, Any] | None = None
) -> Path:
    """Write ``path/config.json`` and ``path/model.safetensors``; returns the folder.

    ``extra``: JSON-serialisable notes stored in ``config.json`` (e.g. training metadata).
    """
    if not isinstance(model, GraspSAM):
        raise TypeError(f"save_graspsam expects a GraspSAM, got {type(model).__name__}")
    out = Path(path)
    if out.suffix == ".safetensors":
        raise ValueError(f"save_graspsam writes a folder, got a file name {out}")
    out.mkdir(parents=True, exist_ok=True)
    state = model.state_dict()
    if not self_contained:
        state = {k: v for k, v in state.items() if not k.startswith(SAM_PREFIX)}
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in state.items()}
    contents = "full" if self_contained else "trainable"
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "contents": contents,
        "config": model.config.to_dict(),
        "sam_fingerprint": sam_fingerprint(model),
        "sam_source": getattr(model, "sam_source", None),
        "extra": extra or {},
    }
    text = json.dumps(header, indent=2, allow_nan=False)
    save_file(tensors, str(out / WEIGHTS_NAME), metadata={"graspsam": json.dumps(header)})
    (out / CONFIG_NAME).write_text(text + "\n")
    return out


def _parse_header(text: str, where: str) -> dict[str, Any]:
    try:
        header = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise CheckpointError(f"{where} is not valid JSON: {e}") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{where} must be a JSON object (format, config, ...), got a "
                              f"{type(header).__name__}")
    if not isinstance(header.get("config", {}), dict):
        raise CheckpointError(f"{where}: 'config' must be a JSON object, got a "
                              f"{type(header['config']).__name__}")
    return header


def _read_header(path: Path) -> tuple[dict[str, Any], Path]:
    if path.is_dir():
        weights, config_file = path / WEIGHTS_NAME, path / CONFIG_NAME
        if not weights.is_file():
            raise CheckpointError(f"{path} holds no {WEIGHTS_NAME}")
        if not config_file.is_file():
            raise CheckpointError(f"{path} holds no {CONFIG_NAME}")
        return _parse_header(config_file.read_text(errors="replace"), str(config_file)), weights
    if not path.is_file():
        raise CheckpointError(f"GraspSAM checkpoint not found: {path}")
    meta = read_safetensors_metadata(path)
    if "graspsam" in meta:
        return _parse_header(meta["graspsam"], f"the 'graspsam' header of {path}"), path
    sibling = path.parent / CONFIG_NAME
    if sibling.is_file():
        return _parse_header(sibling.read_text(errors="replace"), str(sibling)), path
    raise CheckpointError(f"{path} has no GraspSAM config (no 'graspsam' header, no {CONFIG_NAME} beside it)")


def read_config(path: str | Path) -> GraspSAMConfig:
    """The :class:`GraspSAMConfig` a saved model was built with, without loading its weights."""
    header, _weights = _read_header(Path(path))
    return GraspSAMConfig.from_dict(header.get("config", {}))


def _default_sam_source(recorded: str | None, path: Path) -> str | None:
    """The frozen SAM to rebuild when the caller names none: what the model was built from."""
    if recorded is None or recorded == "pretrained":
        return recorded  # random (seeded) init, or the official file from the weights cache
    if Path(recorded).expanduser().is_file():
        return recorded
    raise CheckpointError(
        f"{path} holds only the trained parts; its frozen SAM came from {recorded}, which does not exist "
        f"here: pass sam_checkpoint=<the same MobileSAM/EfficientSAM file> (or 'pretrained')"
    )


def load_graspsam(
    path: str | Path,
    sam_checkpoint: str | Path | None = None,
    *,
    check_sam: bool = True,
    map_location: str | torch.device = "cpu",
) -> GraspSAM:
    """Load a model written by :func:`save_graspsam` (a folder or its ``model.safetensors``).

    For a trainable-only file, ``sam_checkpoint`` is the official SAM file the model was trained on
    (a path, or ``"pretrained"`` for the weights cache); by default the source recorded at saving
    is used. With ``check_sam`` the SAM's fingerprint must match the one recorded at saving. A
    self-contained file takes no ``sam_checkpoint``.
    """
    path = Path(path)
    header, weights = _read_header(path)
    if header.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a GraspSAM checkpoint (format={header.get('format')!r})")
    if header.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has format_version {header.get('format_version')!r}; this version reads {FORMAT_VERSION}"
        )
    contents = header.get("contents")
    if contents not in ("full", "trainable"):
        raise CheckpointError(f"{path}: unknown contents {contents!r} (expected 'full' or 'trainable')")
    try:
        config = GraspSAMConfig.from_dict(header["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: bad config: {e}") from None
    if contents == "full" and sam_checkpoint is not None:
        raise ValueError(f"{path} is self-contained (holds SAM); do not pass sam_checkpoint")

    try:
        tensors = load_file(str(weights), device="cpu")
    except (SafetensorError, OSError) as e:
        raise CheckpointError(f"{weights} cannot be read as safetensors: {e}") from None

    if sam_checkpoint is None and contents == "trainable":
        sam_checkpoint = _default_sam_source(header.get("sam_source"), path)
    model = build_graspsam_from_config(config, None if sam_checkpoint is None else str(sam_checkpoint))
    expected = model.state_dict()
    if contents == "trainable":
        expected = {k: v for k, v in expected.items() if not k.startswith(SAM_PREFIX)}
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            f"{weights} does not match {config.name or config.backbone} ({contents}): "
            f"{len(missing)} missing keys {missing[:5]}, {len(unexpected)} unexpected keys {unexpected[:5]}"
        )
    for key, value in tensors.items():
        if tuple(value.shape) != tuple(expected[key].shape):
            raise CheckpointError(
                f"{weights}: '{key}' has shape {tuple(value.shape)}, "
                f"model expects {tuple(expected[key].shape)}"
            )
    model.load_state_dict(tensors, strict=contents == "full")

    if check_sam and contents == "trainable":
        found, recorded = sam_fingerprint(model), header.get("sam_fingerprint")
        if recorded and found != recorded:
            source = sam_checkpoint if sam_checkpoint is not None else "a random SAM (no sam_checkpoint)"
            raise CheckpointError(
                f"{path} was trained on a different frozen SAM than {source}: fingerprint {found[:12]}... "
                f"!= recorded {recorded[:12]}... (pass the SAM checkpoint used for training, "
                f"or check_sam=False to load anyway)"
            )
    return model.to(map_location)
