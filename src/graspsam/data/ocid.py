"""OCID_grasp (Ainetter & Fraundorfer, ICRA 2021), one sample per (image, annotated object class).

Layout: each sequence folder (``<set>/<surface>/<view>/.../seqNN/``, five levels below the root)
holds ``rgb/<name>.png`` (640 x 480), ``depth/<name>.png`` (uint16 millimetres, 0 = invalid),
``seg_mask_labeled_combi/<name>.png`` (per-pixel class id, 0 = background),
``Annotations/<name>.txt`` (all rectangles, Cornell-style 4 lines of ``x y``) and
``Annotations_per_class/<name>/<class_id>/<name>.txt`` (the same rectangles by object class).
``ROOT/data_split/{training_0,validation_0}.txt`` list ``<seq_path>,<image_name>`` lines: they give
``split='train'`` and ``'val'``; ``'all'`` takes every image. The object mask is
``seg == class_id``; the split key is ``<seq_path>,<image_name>``; the id appends ``#<class_id>``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from graspsam.data.base import GraspDataset, SampleRecord, depth_to_metres
from graspsam.data.cornell import parse_cornell_rectangles
from graspsam.data.errors import DatasetError
from graspsam.data.io import read_gray, read_rgb, read_text

LAYOUT = """\
  ROOT/<set>/.../seqNN/rgb/<name>.png
                       depth/<name>.png                      (uint16 mm)
                       seg_mask_labeled_combi/<name>.png     (class id per pixel)
                       Annotations_per_class/<name>/<class_id>/<name>.txt
  ROOT/data_split/training_0.txt, validation_0.txt           (<seq_path>,<image_name>)"""

_SPLIT_FILES = {"train": "training_0.txt", "val": "validation_0.txt"}


class OCIDGraspDataset(GraspDataset):
    """OCID_grasp. ``depth``: ``None`` or ``'png'``; ``split``: 'all', 'train' or 'val'."""

    format = "ocid"
    layout = LAYOUT
    depth_choices = (None, "png")

    def __init__(self, root: str | Path, split: str = "all", *, depth: str | None = None, **kw: Any) -> None:
        if split not in ("all", "train", "val"):
            raise ValueError(
                f"OCID_grasp splits are 'all', 'train' and 'val' (data_split/*.txt), got {split!r}"
            )
        # The base class only knows Base/New lists; OCID's own split files are applied here.
        super().__init__(root, "all", depth=depth, **kw)
        self.split = split
        if split != "all":
            path = self.root / "data_split" / _SPLIT_FILES[split]
            listed = {line.strip() for line in read_text(path).splitlines() if line.strip()}
            self.records = [r for r in self.records if r.key in listed]
            found = {r.key for r in self.records}
            self.missing_keys = sorted(listed - found)

    def discover(self) -> list[SampleRecord]:
        records = []
        for cls_dir in sorted(self.root.rglob("Annotations_per_class/*/*")):
            if not cls_dir.is_dir() or not cls_dir.name.isdigit():
                continue
            name = cls_dir.parent.name
            seq = cls_dir.parent.parent.parent
            ann = cls_dir / f"{name}.txt"
            if not ann.is_file():
                continue
            rel = seq.relative_to(self.root).as_posix()
            key = f"{rel},{name}.png"
            files = {
                "grasps": ann,
                "rgb": seq / "rgb" / f"{name}.png",
                "depth": seq / "depth" / f"{name}.png",
                "mask": seq / "seg_mask_labeled_combi" / f"{name}.png",
            }
            records.append(
                SampleRecord(
                    id=f"{key}#{cls_dir.name}", key=key, files=files, info={"class_id": int(cls_dir.name)}
                )
            )
        return records

    def read(self, record: SampleRecord, depth: str | None) -> dict[str, Any]:
        f = record.files
        grasps, reasons = parse_cornell_rectangles(read_text(f["grasps"]), f["grasps"])
        image = read_rgb(f["rgb"])
        seg = read_gray(f["mask"])
        mask = seg == record.info["class_id"]
        d = None
        if depth is not None:
            raw = read_gray(f["depth"])
            if raw.dtype != np.uint16:
                raise DatasetError(
                    f"{f['depth']}: expected a uint16 millimetre depth PNG, got {raw.dtype}", f["depth"]
                )
            d = depth_to_metres(raw, 0.001)
        return {
            "image": image,
            "mask": mask,
            "grasps": grasps,
            "depth": d,
            "text": None,
            "meta": {
                "skipped": sum(reasons.values()),
                "skip_reasons": reasons,
                "class_id": record.info["class_id"],
            },
        }
