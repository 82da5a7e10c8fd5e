"""Jacquard, read exactly as distributed (``Jacquard_Dataset_*.zip`` / ``Jacquard_Samples``).

Files per (view, object): ``<v>_<obj>_RGB.png`` (1024 x 1024 RGB), ``<v>_<obj>_mask.png`` (grey
0/255), ``<v>_<obj>_grasps.txt`` (one ``x;y;theta_deg;opening;jaw`` grasp a line, CRLF, theta in
image axes i.e. clockwise on screen, hence negated), ``<v>_<obj>_perfect_depth.tiff`` (rendered) and
``<v>_<obj>_stereo_depth.tiff`` (simulated stereo, -1 = invalid), float32 metres, LZW-compressed.
Many lines repeat a grasp with only the jaw changed; every line is kept (the metric takes the max
over them). The split key is the file stem ``<v>_<obj>``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from graspsam.data.base import GraspDataset, SampleRecord, count_reason, drop_implausible, read_depth_tiff
from graspsam.data.errors import DatasetError
from graspsam.data.io import read_gray, read_rgb, read_text
from graspsam.data.splits import jacquard_sort_key
from graspsam.structures.grasps import Grasps

_GRASPS = re.compile(r"^(\d+)_(.+)_grasps\.txt$")

LAYOUT = """\
  ROOT/[Jacquard_Dataset_<k>/]<object>/<view>_<object>_RGB.png
                                  <view>_<object>_mask.png
                                  <view>_<object>_grasps.txt   (x;y;theta_deg;opening;jaw per line)
                                  <view>_<object>_perfect_depth.tiff
                                  <view>_<object>_stereo_depth.tiff"""


def parse_jacquard_grasps(text: str, path: str | Path = "<grasps.txt>") -> tuple[Grasps, dict[str, int]]:
    """Parse a ``*_grasps.txt`` body. Returns the grasps and the skipped lines by reason.

    Blank lines are not grasps. A line that is not five numbers makes the file corrupt
    (:class:`DatasetError` naming the file and line); a line of numbers that cannot be a grasp
    (non-finite, non-positive opening, negative jaw) is skipped and counted.
    """
    rows: list[list[float]] = []
    reasons: dict[str, int] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        parts = line.split(";")
        if len(parts) != 5:
            raise DatasetError(f"{path}, line {lineno}: expected 5 fields x;y;theta;w;h, got {line!r}", path)
        try:
            vals = [float(p) for p in parts]
        except ValueError as exc:
            raise DatasetError(f"{path}, line {lineno}: not a number in {line!r}", path) from exc
        if not all(np.isfinite(vals)):
            count_reason(reasons, "non-finite value")
        elif vals[3] <= 0:
            count_reason(reasons, "non-positive opening")
        elif vals[4] < 0:
            count_reason(reasons, "negative jaw")
        else:
            rows.append(vals)
    return Grasps.from_jacquard(np.array(rows).reshape(-1, 5)), reasons


class JacquardDataset(GraspDataset):
    """Jacquard. ``root`` is any folder above the object folders (searched recursively).

    ``depth``: ``None`` (RGB only, the paper's setting), ``'perfect'`` or ``'stereo'``.
    ``split``: see :mod:`graspsam.data.splits` (Base/New lists shipped with the package).
    """

    format = "jacquard"
    layout = LAYOUT
    packaged_split = "jacquard"
    depth_choices = (None, "perfect", "stereo")

    def sort_key(self, key: str) -> tuple:
        return jacquard_sort_key(key)

    def discover(self) -> list[SampleRecord]:
        records = []
        for path in sorted(self.root.rglob("*_grasps.txt")):
            m = _GRASPS.match(path.name)
            if not m:
                continue
            view, obj = m.groups()
            stem = f"{view}_{obj}"
            d = path.parent
            files = {
                "grasps": path,
                "rgb": d / f"{stem}_RGB.png",
                "mask": d / f"{stem}_mask.png",
                "perfect_depth": d / f"{stem}_perfect_depth.tiff",
                "stereo_depth": d / f"{stem}_stereo_depth.tiff",
                "camera": d / f"{stem}_camera.json",  # the simulator's extra; real Jacquard has none
            }
            records.append(SampleRecord(id=stem, key=stem, files=files))
        return records

    def read(self, record: SampleRecord, depth: str | None) -> dict[str, Any]:
        f = record.files
        grasps, reasons = parse_jacquard_grasps(read_text(f["grasps"]), f["grasps"])
        image = read_rgb(f["rgb"])
        grasps = drop_implausible(grasps, reasons, image.shape)
        mask = read_gray(f["mask"]) > 127
        d = None
        if depth is not None:
            d = read_depth_tiff(f[f"{depth}_depth"])
        return {
            "image": image,
            "mask": mask,
            "grasps": grasps,
            "depth": d,
            "text": None,
            "meta": {"skipped": sum(reasons.values()), "skip_reasons": reasons, "depth_kind": depth},
        }
