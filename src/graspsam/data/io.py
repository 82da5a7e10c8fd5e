"""Readers for the files the benchmarks ship, each raising :class:`DatasetError` naming the file.

Nothing here executes code from a file: tensors load with ``torch.load(weights_only=True)``,
arrays with ``np.load(allow_pickle=False)`` and pickles (scene descriptions, split lists) through
:func:`load_plain_pickle`, which only rebuilds plain data (str, numbers, lists, tuples, dicts, sets).
"""

from __future__ import annotations

import io
import json
import pickle
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from graspsam.data.errors import DatasetError


def _need(path: Path) -> None:
    if not path.is_file():
        raise DatasetError(f"missing file {path}", path)


def read_rgb(path: str | Path) -> np.ndarray:
    """HWC uint8 RGB from a PNG/JPEG (grey or RGBA images are converted)."""
    from PIL import Image

    path = Path(path)
    _need(path)
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
    except Exception as exc:
        raise DatasetError(f"cannot read image {path}: {exc}", path) from exc


def read_gray(path: str | Path) -> np.ndarray:
    """(H, W) array of a single-channel PNG, as stored (uint8 or uint16)."""
    from PIL import Image

    path = Path(path)
    _need(path)
    try:
        with Image.open(path) as im:
            if im.mode in ("RGB", "RGBA", "P"):
                im = im.convert("L")
            return np.asarray(im).copy()
    except Exception as exc:
        raise DatasetError(f"cannot read image {path}: {exc}", path) from exc


def read_tiff(path: str | Path) -> np.ndarray:
    """(H, W) float32 from a (possibly LZW-compressed) TIFF, as Jacquard and Cornell depth ship."""
    path = Path(path)
    _need(path)
    try:
        import tifffile
    except ImportError as exc:  # pragma: no cover - tifffile is in the 'data' extra
        raise DatasetError(f"reading {path} needs tifffile: pip install 'graspsam[data]'", path) from exc
    try:
        arr = tifffile.imread(path)
    except Exception as exc:
        hint = " (LZW TIFFs also need imagecodecs)" if "imagecodecs" in str(exc) else ""
        raise DatasetError(f"cannot read TIFF {path}: {exc}{hint}", path) from exc
    arr = np.asarray(arr)
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise DatasetError(f"expected a single-channel depth image in {path}, got shape {arr.shape}", path)
    return arr.astype(np.float32, copy=False)


def read_npy(path: str | Path) -> np.ndarray:
    path = Path(path)
    _need(path)
    try:
        return np.load(path, allow_pickle=False)
    except Exception as exc:
        raise DatasetError(f"cannot read array {path}: {exc}", path) from exc


def read_pt_tensor(path: str | Path) -> np.ndarray:
    """A ``torch.save``d tensor (or array) as float64 numpy, loaded with ``weights_only=True``."""
    import torch

    path = Path(path)
    _need(path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise DatasetError(f"cannot read tensor file {path}: {exc}", path) from exc
    if isinstance(obj, torch.Tensor):
        return obj.detach().double().numpy()
    if isinstance(obj, np.ndarray):
        return obj.astype(np.float64)
    raise DatasetError(f"expected a tensor in {path}, found {type(obj).__name__}", path)


def read_text(path: str | Path) -> str:
    path = Path(path)
    _need(path)
    try:
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path} is not UTF-8 text: {exc}", path) from exc


def read_camera_intrinsics(path: str | Path) -> np.ndarray:
    """The 3 x 3 camera matrix K of a simulator camera file (``camera.intrinsics`` of the JSON that
    ``graspsam sim generate`` writes beside each image)."""
    path = Path(path)
    try:
        k = np.asarray(json.loads(read_text(path))["camera"]["intrinsics"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"{path}: no camera intrinsics ({type(exc).__name__}: {exc})", path) from None
    if k.shape != (3, 3) or not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise DatasetError(f"{path}: camera intrinsics must be a 3 x 3 matrix with positive fx, fy", path)
    return k


class _PlainUnpickler(pickle.Unpickler):
    """Rebuilds only what the pickle opcodes themselves encode (str, bytes, numbers, None, bool,
    list, tuple, dict, set): any reference to a class or function is refused, so nothing runs."""

    _ALLOWED: ClassVar[set[tuple[str, str]]] = {
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "bytearray"),
    }

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in self._ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}: only plain data is allowed")


def load_plain_pickle(path: str | Path) -> Any:
    """Load a pickle that must contain plain data only; anything else raises :class:`DatasetError`."""
    path = Path(path)
    _need(path)
    try:
        return _PlainUnpickler(io.BytesIO(path.read_bytes())).load()
    except Exception as exc:
        raise DatasetError(f"cannot read {path} as a plain-data pickle: {exc}", path) from exc
