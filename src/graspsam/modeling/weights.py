"""Official checkpoint files: cache, download, safe reading and strict loading.

* Cache folder: ``$GRASPSAM_HOME/checkpoints`` if ``GRASPSAM_HOME`` is set, else
  ``<torch hub dir>/checkpoints`` (``$TORCH_HOME/hub/checkpoints``, by default
  ``~/.cache/torch/hub/checkpoints``, where torch itself caches downloaded weights).
* A local path never touches the network. The network is used only to fetch a registered file that is
  not in the cache; ``GRASPSAM_OFFLINE=1`` forbids that too. When the file cannot be fetched, the
  error names the file, its URL and the exact path to put it at.
* Reading: ``.safetensors`` through safetensors; anything else through
  ``torch.load(weights_only=True)``, so a pickle that would run code is refused. Containers: a flat
  state dict (``mobile_sam.pt``), ``{"model": state_dict}`` (``efficient_sam_vit{t,s}.pt``), and an
  outer zip archive holding one such ``.pt`` file (``efficient_sam_vits.pt.zip``; note torch's own
  format is a zip too, which is told apart by its ``data.pkl`` record).
* Loading is strict: every missing, unexpected, mis-shaped or wrongly typed key is an error that
  names it. The only exception is the explicit :data:`OPTIONAL_KEYS` list.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from torch import nn

__all__ = [
    "OPTIONAL_KEYS",
    "CheckpointError",
    "cache_dir",
    "download",
    "load_state_dict_strict",
    "read_state_dict",
    "sha256sum",
]

# Checkpoint keys a model may lack, or a checkpoint may lack, without being an error. Only the
# parameters that no forward pass uses belong here.
OPTIONAL_KEYS: dict[str, tuple[str, ...]] = {
    # TinyViT's ImageNet classifier (LayerNorm 320 + Linear 320->1000 = 321,640 parameters): kept in
    # mobile_sam.pt, never called by MobileSAM. Built by default so the keys equal the official file;
    # build_sam("mobile_sam", classification_head=False) leaves it out and loading skips these keys.
    "mobile_sam": ("image_encoder.norm_head.", "image_encoder.head."),
    "efficient_sam": (),
}

_MAX_LISTED = 8
# The largest official file (EfficientSAM-S) is ~106 MB; refuse archives that would unpack to far more.
_MAX_INNER_BYTES = 4 << 30


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable, unsafe, or does not fit the model."""


def read_safetensors_metadata(path: Path) -> dict[str, str]:
    """The string header of a safetensors file (``{}`` when it has none); a clear error otherwise."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except (SafetensorError, OSError) as e:
        raise CheckpointError(f"{path} is not a safetensors file: {e}") from None


def cache_dir() -> Path:
    """Folder where registered checkpoint files are looked up and downloaded to."""
    home = os.environ.get("GRASPSAM_HOME")
    if home:
        return Path(home).expanduser() / "checkpoints"
    return Path(torch.hub.get_dir()) / "checkpoints"


def sha256sum(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _fetch_url(url: str, dst: Path, progress: bool) -> None:
    """Network access lives here alone (tests replace it)."""
    torch.hub.download_url_to_file(url, str(dst), progress=progress)


def verify_file(path: Path, size: int | None, sha256: str | None) -> None:
    if size is not None and path.stat().st_size != size:
        raise CheckpointError(
            f"{path} has {path.stat().st_size:,} bytes, expected {size:,}: incomplete or a different file"
        )
    if sha256 is not None:
        got = sha256sum(path)
        if got != sha256.lower():
            raise CheckpointError(f"{path} has SHA-256 {got}, expected {sha256}: corrupt or a different file")


def download(
    url: str,
    filename: str,
    *,
    size: int | None = None,
    sha256: str | None = None,
    what: str = "checkpoint",
    progress: bool = True,
) -> Path:
    """Return the cached ``filename``, downloading it from ``url`` first if it is not there.

    The download goes to a temporary name and is checked (size, SHA-256) before it is moved into
    place, so an interrupted or corrupt download never poisons the cache.
    """
    dest = cache_dir() / filename
    if dest.is_file():
        verify_file(dest, size, sha256)
        return dest
    hint = (
        f"Download {url} on a machine with internet access and put it at {dest} "
        f"(or pass the file's path as checkpoint=..., or set GRASPSAM_HOME to use another cache)."
    )
    if os.environ.get("GRASPSAM_OFFLINE", "") not in ("", "0"):
        raise CheckpointError(
            f"{what} file {filename} is not in the cache and GRASPSAM_OFFLINE is set. {hint}"
        )
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(dest.name + ".part")
    try:
        _fetch_url(url, tmp, progress)
    except Exception as exc:  # urllib/http/socket errors all mean the same thing to the user
        tmp.unlink(missing_ok=True)
        raise CheckpointError(
            f"could not download {what} file {filename} ({type(exc).__name__}: {exc}). {hint}"
        ) from exc
    try:
        verify_file(tmp, size, sha256)
    except CheckpointError:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(dest)
    return dest


def _torch_load(source: str | Path | io.BytesIO, label: str) -> object:
    try:
        return torch.load(source, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # weights_only admits tensors and plain containers only; a pickle that imports a function or
        # class (how a pickle runs code), or that is not a pickle at all, stops here.
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        reason = next((ln for ln in lines if "GLOBAL" in ln or "operand" in ln), lines[-1] if lines else "")
        raise CheckpointError(
            f"refused to load {label}: it is not a plain tensor checkpoint "
            f"(torch.load(weights_only=True): {reason}). Files whose pickle needs code are "
            "never executed; re-save the weights as a plain state dict or safetensors"
        ) from exc
    except (RuntimeError, EOFError, OSError) as exc:
        raise CheckpointError(f"could not read {label} as a torch checkpoint: {exc}") from exc
    except (IndexError, KeyError, ValueError, TypeError, AttributeError, MemoryError) as exc:
        # What the unpickler raises on bytes that are not a pickle at all (random or damaged data).
        raise CheckpointError(
            f"could not read {label} as a torch checkpoint: it is not one, or it is damaged "
            f"({type(exc).__name__}: {exc})"
        ) from exc


def _read_outer_zip(path: Path) -> object | None:
    """If ``path`` is a plain zip archive holding a checkpoint (not torch's zip format), load it."""
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        if any(n == "data.pkl" or n.endswith("/data.pkl") for n in names):
            return None  # torch's own serialisation format
        inner = [
            n
            for n in names
            if n.endswith((".pt", ".pth", ".bin", ".safetensors")) and not n.startswith("__MACOSX")
        ]
        if len(inner) != 1:
            raise CheckpointError(
                f"zip archive {path} should hold exactly one .pt/.pth/.safetensors file, "
                f"found {inner or names[:_MAX_LISTED]}"
            )
        size = zf.getinfo(inner[0]).file_size
        if size > _MAX_INNER_BYTES:
            raise CheckpointError(
                f"{path}: {inner[0]} unpacks to {size:,} bytes, more than any SAM checkpoint"
            )
        data = zf.read(inner[0])
    label = f"{path}!{inner[0]}"
    if inner[0].endswith(".safetensors"):
        from safetensors.torch import load as st_load

        return st_load(data)
    return _torch_load(io.BytesIO(data), label)


def _unwrap(obj: object, label: str) -> dict[str, torch.Tensor]:
    if isinstance(obj, Mapping) and "model" in obj and isinstance(obj["model"], Mapping):
        obj = obj["model"]
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{label} holds a {type(obj).__name__}, expected a state dict")
    bad = [k for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(
            f"{label} is not a flat state dict or {{'model': state_dict}}: entries "
            f"{bad[:_MAX_LISTED]} are not tensors"
        )
    return dict(obj)


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a checkpoint file safely and return its state dict (see the module docstring)."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise CheckpointError(f"checkpoint file not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            return load_file(str(path))
        except Exception as exc:
            raise CheckpointError(f"could not read {path} as safetensors: {exc}") from exc
    obj = None
    if zipfile.is_zipfile(path):
        try:
            obj = _read_outer_zip(path)
        except zipfile.BadZipFile as exc:
            raise CheckpointError(f"{path} is a damaged zip archive: {exc}") from exc
    if obj is None:
        obj = _torch_load(path, str(path))
    return _unwrap(obj, str(path))


def _listing(keys: Sequence[str]) -> str:
    shown = ", ".join(keys[:_MAX_LISTED])
    return shown + (f", ... ({len(keys)} in all)" if len(keys) > _MAX_LISTED else "")


def load_state_dict_strict(
    model: nn.Module,
    state_dict: Mapping[str, torch.Tensor],
    *,
    optional_prefixes: Sequence[str] = (),
    source: str = "checkpoint",
) -> list[str]:
    """Load ``state_dict`` into ``model``, failing on any key mismatch outside ``optional_prefixes``.

    Returns the checkpoint keys that were skipped (optional keys the model does not have).
    """
    expected = model.state_dict()
    optional = tuple(optional_prefixes)

    def is_optional(k: str) -> bool:
        return bool(optional) and k.startswith(optional)

    missing = [k for k in expected if k not in state_dict and not is_optional(k)]
    unexpected = [k for k in state_dict if k not in expected and not is_optional(k)]
    skipped = [k for k in state_dict if k not in expected and is_optional(k)]
    wrong_shape = [
        f"{k} (checkpoint {tuple(v.shape)}, model {tuple(expected[k].shape)})"
        for k, v in state_dict.items()
        if k in expected and v.shape != expected[k].shape
    ]
    wrong_type = [
        f"{k} (checkpoint {v.dtype}, model {expected[k].dtype})"
        for k, v in state_dict.items()
        if k in expected and v.is_floating_point() != expected[k].is_floating_point()
    ]
    problems = []
    if missing:
        problems.append(f"missing keys: {_listing(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {_listing(unexpected)}")
    if wrong_shape:
        problems.append(f"mis-shaped keys: {_listing(wrong_shape)}")
    if wrong_type:
        problems.append(f"keys of the wrong type: {_listing(wrong_type)}")
    if problems:
        raise CheckpointError(f"{source} does not match the model: " + "; ".join(problems))
    to_load = {k: v for k, v in state_dict.items() if k in expected}
    result = model.load_state_dict(to_load, strict=False)
    leftover = [k for k in result.missing_keys if not is_optional(k)]
    if leftover or result.unexpected_keys:  # cannot happen after the checks above; guard anyway
        raise CheckpointError(
            f"{source}: load_state_dict reported missing {leftover}, unexpected {result.unexpected_keys}"
        )
    return skipped
