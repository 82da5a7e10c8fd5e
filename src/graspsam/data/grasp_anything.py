"""Grasp-Anything and Grasp-Anything++, read with the folder names of the Hugging Face release.

Grasp-Anything (``airvlab/Grasp-Anything``), one sample per (image, object)::

    ROOT/image/<sha>.jpg                       416 x 416 RGB
    ROOT/grasp_label_positive/<sha>_<k>.pt     float32 [N, 6]: quality, x, y, w, h, theta_deg
    ROOT/mask/<sha>_<k>.npy                    416 x 416 object mask (0/1)
    ROOT/scene_description/<sha>.pkl           (scene text, [object names]); object k = names[k]

``w`` is the opening, ``h`` the jaw, theta in image axes (negated on load, as the official loader
does). The object index may have several digits (the official ``_\\d{1}`` regex missed k >= 10).

Grasp-Anything++ (``airvlab/Grasp-Anything-pp``), one sample per (image, object, part), with the
images of the base set::

    ROOT/grasp_instructions/<sha>_<k>_<part>.pkl   the instruction (a plain string)
    ROOT/grasp_label_positive/<sha>_<k>_<part>.pt  as above
    ROOT/part_mask/<sha>_<k>_<part>.npy            part mask
    IMAGE_DIR/<sha>.jpg                           (default ROOT/image)

The split key of a ++ sample is its object's ``<sha>_<k>``: the Base/New lists are object-level.
Pickles are read with a plain-data-only unpickler; tensors with ``weights_only=True``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from graspsam.data.base import GraspDataset, SampleRecord, count_reason, read_depth_tiff
from graspsam.data.errors import DatasetError
from graspsam.data.io import load_plain_pickle, read_npy, read_pt_tensor, read_rgb
from graspsam.structures.grasps import Grasps

_STEM = re.compile(r"^([0-9A-Za-z]+)_(\d+)$")
_STEM_PP = re.compile(r"^([0-9A-Za-z]+)_(\d+)_(\d+)$")

LAYOUT = """\
  ROOT/image/<sha>.jpg
  ROOT/grasp_label_positive/<sha>_<k>.pt     ([N, 6] tensor: q, x, y, w, h, theta_deg)
  ROOT/mask/<sha>_<k>.npy
  ROOT/scene_description/<sha>.pkl           (optional: (scene text, [object names]))"""

LAYOUT_PP = """\
  ROOT/grasp_label_positive/<sha>_<k>_<part>.pt
  ROOT/part_mask/<sha>_<k>_<part>.npy
  ROOT/grasp_instructions/<sha>_<k>_<part>.pkl   (instruction string)
  IMAGE_DIR/<sha>.jpg                           (the Grasp-Anything images; default ROOT/image)"""


def parse_grasp_anything_rows(rows: np.ndarray, path: str | Path = "<.pt>") -> tuple[Grasps, dict[str, int]]:
    """``[N, 6]`` label rows -> grasps (quality 1) and the skipped rows by reason."""
    r = np.asarray(rows, dtype=np.float64)
    if r.size == 0:
        return Grasps.empty(), {}
    if r.ndim == 1 and r.shape[0] == 6:
        r = r[None]
    if r.ndim != 2 or r.shape[1] != 6:
        raise DatasetError(
            f"{path}: expected a [N, 6] grasp tensor (q, x, y, w, h, theta), got {r.shape}", path
        )
    reasons: dict[str, int] = {}
    finite = np.isfinite(r).all(axis=1)
    ok = finite & (r[:, 3] > 0) & (r[:, 4] >= 0)
    if (~finite).any():
        reasons["non-finite value"] = int((~finite).sum())
    for cond, why in (
        (finite & (r[:, 3] <= 0), "non-positive opening"),
        (finite & (r[:, 4] < 0), "negative jaw"),
    ):
        for _ in range(int((cond & ~ok).sum())):
            count_reason(reasons, why)
    return Grasps.from_grasp_anything(r[ok]), reasons


def _read_mask(path: Path) -> np.ndarray:
    m = read_npy(path)
    if m.ndim == 3 and m.shape[-1] == 1:
        m = m[..., 0]
    if m.ndim != 2:
        raise DatasetError(f"{path}: expected an (H, W) mask, got shape {m.shape}", path)
    return m > 0


class GraspAnythingDataset(GraspDataset):
    """Grasp-Anything: RGB only (the dataset has no depth).

    ``depth='perfect'`` reads ``depth/<sha>.tiff``, which only folders written by ``graspsam sim
    generate`` have (with ``camera/<sha>.json``, the sample's ``intrinsics``).
    """

    format = "grasp-anything"
    layout = LAYOUT
    packaged_split = "grasp_anything"
    depth_choices = (None, "perfect")

    def discover(self) -> list[SampleRecord]:
        labels = self.root / "grasp_label_positive"
        records = []
        for path in sorted(labels.glob("*.pt")) if labels.is_dir() else []:
            m = _STEM.match(path.stem)
            if not m:
                continue
            sha, _k = m.groups()
            files = {
                "grasps": path,
                "rgb": self.root / "image" / f"{sha}.jpg",
                "mask": self.root / "mask" / f"{path.stem}.npy",
                "scene_description": self.root / "scene_description" / f"{sha}.pkl",
                # The simulator's extras; the real dataset has neither.
                "perfect_depth": self.root / "depth" / f"{sha}.tiff",
                "camera": self.root / "camera" / f"{sha}.json",
            }
            records.append(SampleRecord(id=path.stem, key=path.stem, files=files))
        return records

    def read(self, record: SampleRecord, depth: str | None) -> dict[str, Any]:
        f = record.files
        grasps, reasons = parse_grasp_anything_rows(read_pt_tensor(f["grasps"]), f["grasps"])
        image = read_rgb(f["rgb"])
        mask = _read_mask(f["mask"])
        text, scene = None, None
        if f["scene_description"].is_file():
            desc = load_plain_pickle(f["scene_description"])
            scene, names = _scene_names(desc, f["scene_description"])
            k = int(record.key.rpartition("_")[2])
            if k >= len(names):
                raise DatasetError(
                    f"{f['scene_description']} lists {len(names)} objects, {record.id} needs index {k}",
                    f["scene_description"],
                )
            text = names[k]
        d = None
        if depth is not None:
            path = f["perfect_depth"]
            if not path.is_file():
                raise DatasetError(f"missing file {path}: Grasp-Anything has no depth; depth={depth!r} reads "
                                   "the one `graspsam sim generate` writes", path)
            d = read_depth_tiff(path)
        return {
            "image": image,
            "mask": mask,
            "grasps": grasps,
            "depth": d,
            "text": text,
            "meta": {"skipped": sum(reasons.values()), "skip_reasons": reasons, "scene": scene},
        }


def _scene_names(desc: Any, path: Path) -> tuple[str | None, list[str]]:
    if isinstance(desc, (tuple, list)) and len(desc) == 2 and isinstance(desc[1], (list, tuple)):
        scene, names = desc
        if all(isinstance(n, str) for n in names):
            return (scene if isinstance(scene, str) else None), list(names)
    raise DatasetError(f"{path}: expected (scene text, [object names]), found {type(desc).__name__}", path)


class GraspAnythingPPDataset(GraspDataset):
    """Grasp-Anything++: part-level grasps with an instruction each (``text``)."""

    format = "grasp-anything-pp"
    layout = LAYOUT_PP
    packaged_split = "grasp_anything"

    def __init__(
        self, root: str | Path, split: str = "all", *, image_dir: str | Path | None = None, **kw: Any
    ):
        self.image_dir = Path(image_dir) if image_dir is not None else Path(root) / "image"
        super().__init__(root, split, **kw)

    def discover(self) -> list[SampleRecord]:
        labels = self.root / "grasp_label_positive"
        records = []
        for path in sorted(labels.glob("*.pt")) if labels.is_dir() else []:
            m = _STEM_PP.match(path.stem)
            if not m:
                continue
            sha, k, _part = m.groups()
            files = {
                "grasps": path,
                "rgb": self.image_dir / f"{sha}.jpg",
                "mask": self.root / "part_mask" / f"{path.stem}.npy",
                "instruction": self.root / "grasp_instructions" / f"{path.stem}.pkl",
            }
            records.append(SampleRecord(id=path.stem, key=f"{sha}_{k}", files=files))
        return records

    def read(self, record: SampleRecord, depth: str | None) -> dict[str, Any]:
        f = record.files
        grasps, reasons = parse_grasp_anything_rows(read_pt_tensor(f["grasps"]), f["grasps"])
        image = read_rgb(f["rgb"])
        mask = _read_mask(f["mask"])
        text = load_plain_pickle(f["instruction"])
        if isinstance(text, (list, tuple)) and len(text) == 1:
            text = text[0]
        if not isinstance(text, str):
            raise DatasetError(
                f"{f['instruction']}: expected an instruction string, found {type(text).__name__}",
                f["instruction"],
            )
        return {
            "image": image,
            "mask": mask,
            "grasps": grasps,
            "depth": None,
            "text": text.strip(),
            "meta": {"skipped": sum(reasons.values()), "skip_reasons": reasons},
        }
