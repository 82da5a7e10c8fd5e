"""What every benchmark loader shares: discovery into records, split filtering, the sample dict.

A loader finds its samples once (``discover``) as :class:`SampleRecord` s — the sample id, its
split key and the files it needs — and reads one on ``__getitem__``. The sample dict is the data
contract of ``docs/architecture.md``::

    image  (H, W, 3) uint8 RGB          depth  (H, W) float32 metres, NaN invalid, or None
    mask   (H, W) bool                  grasps Grasps in image pixels
    key    split key                    split  'base' | 'new' | None (unlisted)
    text   object name / instruction or None
    intrinsics  (3, 3) float64 camera matrix K, or None (only the simulator's folders carry one)
    id     unique sample id (== key unless several samples share an image/key)
    meta   {'format', 'files', 'skipped', 'skip_reasons', ...}
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import Dataset

from graspsam.data.errors import DatasetError
from graspsam.data.io import read_camera_intrinsics, read_tiff
from graspsam.data.splits import SPLIT_NAMES, SplitIndex


@dataclass
class SampleRecord:
    id: str
    key: str
    files: dict[str, Path]
    info: dict[str, Any] = field(default_factory=dict)


class GraspDataset(Dataset):
    """Base class. Subclasses set ``format``, ``layout`` and implement ``discover`` and ``read``."""

    format: str = ""
    layout: str = ""
    packaged_split: str | None = None  # name of the shipped split lists, if any
    depth_choices: tuple[str | None, ...] = (None,)

    def __init__(
        self,
        root: str | Path,
        split: str = "all",
        *,
        depth: str | None = None,
        split_dir: str | Path | None = None,
    ) -> None:
        self.root = Path(root).expanduser()
        if split not in SPLIT_NAMES:
            raise ValueError(f"unknown split {split!r}; choose from {', '.join(SPLIT_NAMES)}")
        if depth not in self.depth_choices:
            raise ValueError(
                f"depth={depth!r} is not available for {self.format}; choose from {self.depth_choices}"
            )
        if not self.root.is_dir():
            raise DatasetError(
                f"dataset folder {self.root} does not exist. Expected layout:\n{self.layout}", self.root
            )
        self.split = split
        self.depth = depth
        records = self.discover()
        if not records:
            raise DatasetError(
                f"no {self.format} samples found under {self.root}. Expected layout:\n{self.layout}",
                self.root,
            )
        ids = [r.id for r in records]
        if len(set(ids)) != len(ids):
            dup = next(i for i in ids if ids.count(i) > 1)
            raise DatasetError(f"sample {dup!r} appears twice under {self.root}", self.root)
        self.splits = self._split_index(split_dir)
        self.all_records = records
        if split == "all":
            self.records = records
            self.missing_keys: list[str] = []
        else:
            if self.splits is None:
                raise DatasetError(
                    f"{self.format} has no Base/New lists: use its 'all' split (graspsam eval --splits "
                    f"all), or put seen.txt and unseen.txt in {self.root / 'splits'}",
                    self.root,
                )
            order = self.splits.order(split)
            self.records = sorted((r for r in records if r.key in order), key=lambda r: (order[r.key], r.id))
            found = {r.key for r in self.records}
            self.missing_keys = [k for k in self.splits.parts[split] if k not in found]

    # --- subclass hooks -----------------------------------------------------------------------
    def discover(self) -> list[SampleRecord]:
        raise NotImplementedError

    def read(self, record: SampleRecord, depth: str | None) -> dict[str, Any]:
        """image, mask, grasps, depth, text and meta (with 'skipped' / 'skip_reasons')."""
        raise NotImplementedError

    def sort_key(self, key: str) -> tuple:
        from graspsam.data.splits import index_sort_key

        return index_sort_key(key)

    # --- common -------------------------------------------------------------------------------
    def _split_index(self, split_dir: str | Path | None) -> SplitIndex | None:
        from graspsam.data.splits import find_split_files, partition, read_key_list

        if self.packaged_split is not None:
            return SplitIndex.for_dataset(self.packaged_split, self.root, split_dir, self.sort_key)
        files = find_split_files(self.root, split_dir)
        if files is None:
            return None
        return SplitIndex(partition(read_key_list(files[0]), read_key_list(files[1]), self.sort_key))

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"sample {index} out of range for {len(self)} samples")
        return self.load(self.records[index])

    def load(self, record: SampleRecord, depth: str | bool | None = True) -> dict[str, Any]:
        """Read one record; ``depth=True`` uses the dataset's depth choice."""
        d = self.depth if depth is True else depth
        sample = self.read(record, d)
        image, mask = sample["image"], sample["mask"]
        if mask.shape != image.shape[:2]:
            raise DatasetError(
                f"mask {mask.shape} and image {image.shape[:2]} sizes differ for sample {record.id}",
                record.files.get("mask", self.root),
            )
        if sample.get("depth") is not None and sample["depth"].shape != image.shape[:2]:
            raise DatasetError(
                f"depth and image sizes differ for sample {record.id}", record.files.get("depth")
            )
        camera = record.files.get("camera")
        intrinsics = read_camera_intrinsics(camera) if camera is not None and camera.is_file() else None
        side = None if self.splits is None else self.splits.side(record.key)
        meta = sample.setdefault("meta", {})
        meta.setdefault("skipped", 0)
        meta.setdefault("skip_reasons", {})
        meta["format"] = self.format
        meta["files"] = {k: str(v) for k, v in record.files.items()}
        return {
            "image": image,
            "depth": sample.get("depth"),
            "mask": mask,
            "grasps": sample["grasps"],
            "key": record.key,
            "split": side,
            "text": sample.get("text"),
            "intrinsics": intrinsics,
            "id": record.id,
            "meta": meta,
        }

    def __repr__(self) -> str:
        return f"{type(self).__name__}(root={str(self.root)!r}, split={self.split!r}, samples={len(self)})"


def depth_to_metres(raw: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """float32 metres with NaN for invalid pixels (non-finite, zero or negative, e.g. Jacquard's -1)."""
    d = raw.astype(np.float32) * np.float32(scale)
    d[~np.isfinite(d) | (d <= 0)] = np.nan
    return d


def read_depth_tiff(path: Path, scale: float = 1.0) -> np.ndarray:
    return depth_to_metres(read_tiff(path), scale)


def count_reason(reasons: dict[str, int], reason: str) -> None:
    reasons[reason] = reasons.get(reason, 0) + 1


def drop_implausible(grasps: Any, reasons: dict[str, int], shape: tuple[int, ...]) -> Any:
    """The grasps that can belong to an ``(H, W)`` image; the others counted in ``reasons``.

    A label file can hold a grasp centred far outside its image, or an opening larger than the image
    (a typo, a unit mix-up, a damaged file): such a grasp is no ground truth, and rasterising it
    (Cornell's mask is the union of the rectangles) could ask for gigabytes.
    """
    h, w = shape[:2]
    diagonal = float(np.hypot(h, w))
    x, y = grasps.center[:, 0], grasps.center[:, 1]
    outside = ~((x >= 0) & (x <= w) & (y >= 0) & (y <= h))
    too_wide = ~outside & ((grasps.width > diagonal) | (grasps.jaw > diagonal))
    for name, flags in (("centre outside the image", outside),
                        ("opening or jaw larger than the image", too_wide)):
        if flags.any():
            reasons[name] = reasons.get(name, 0) + int(flags.sum())
    return grasps[~(outside | too_wide)]
