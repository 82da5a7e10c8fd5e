"""The Cornell grasping dataset (folders ``01/`` .. ``10/``, or any folder of ``pcd*`` files).

Files per scene ``NNNN``: ``pcdNNNNr.png`` (640 x 480 RGB), ``pcdNNNNcpos.txt`` (positive
rectangles: 4 consecutive ``x y`` lines each, x = column, in vertex order, p0 -> p1 along the grasp
axis; CRLF; some vertices are ``NaN NaN``) and ``pcdNNNNd.tiff`` (float32 depth, generated from the
point cloud by GG-CNN's script — the dataset itself ships only ``pcdNNNN.txt`` point clouds).

A rectangle with any NaN vertex is skipped and counted (``meta['skip_reasons']``). Corners are kept
as floats (GG-CNN rounds them to int on load). Cornell has no object mask; ``mask`` is the union of
the positive rectangles, an approximation flagged by ``meta['mask_source'] = 'grasp_rectangles'``
(good enough for a box prompt, not for mask metrics). Split key: ``pcdNNNN``; Cornell has no
Base/New lists (``split='all'``, or user lists in ``ROOT/splits/``).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from graspsam.data.base import GraspDataset, SampleRecord, drop_implausible, read_depth_tiff
from graspsam.data.errors import DatasetError
from graspsam.data.io import read_rgb, read_text
from graspsam.structures.grasps import Grasps
from graspsam.structures.polygons import rasterize_polygon

_CPOS = re.compile(r"^(pcd\d+)cpos\.txt$")

LAYOUT = """\
  ROOT/[01..10/]pcd<NNNN>r.png
                pcd<NNNN>cpos.txt   (4 lines 'x y' per rectangle)
                pcd<NNNN>d.tiff     (optional depth, from GG-CNN's generate_cornell_depth)"""


def parse_cornell_rectangles(text: str, path: str | Path = "<cpos.txt>") -> tuple[Grasps, dict[str, int]]:
    """Parse a ``pcd*cpos.txt`` body into grasps, skipping (and counting) rectangles with NaN vertices."""
    pts: list[tuple[float, float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise DatasetError(f"{path}, line {lineno}: expected 'x y', got {line!r}", path)
        try:
            pts.append((float(parts[0]), float(parts[1])))
        except ValueError as exc:
            raise DatasetError(f"{path}, line {lineno}: not a number in {line!r}", path) from exc
    if len(pts) % 4:
        raise DatasetError(f"{path}: {len(pts)} vertices is not a whole number of 4-vertex rectangles", path)
    corners = np.array(pts, dtype=np.float64).reshape(-1, 4, 2)
    reasons: dict[str, int] = {}
    finite = np.isfinite(corners).all(axis=(1, 2))
    if (~finite).any():
        reasons["NaN vertex"] = int((~finite).sum())
    return Grasps.from_cornell(corners[finite]), reasons


def rectangles_mask(grasps: Grasps, shape: tuple[int, int]) -> np.ndarray:
    """Union of the rectangles, rasterised like the metric's polygons."""
    mask = np.zeros(shape, bool)
    for poly in grasps.corners:
        rr, cc = rasterize_polygon(poly)
        keep = (rr < shape[0]) & (cc < shape[1])
        mask[rr[keep], cc[keep]] = True
    return mask


class CornellDataset(GraspDataset):
    """Cornell. ``depth``: ``None`` or ``'tiff'`` (the generated ``pcdNNNNd.tiff``)."""

    format = "cornell"
    layout = LAYOUT
    depth_choices = (None, "tiff")

    def discover(self) -> list[SampleRecord]:
        records = []
        for path in sorted(self.root.rglob("pcd*cpos.txt")):
            m = _CPOS.match(path.name)
            if not m:
                continue
            stem = m.group(1)
            d = path.parent
            files = {"grasps": path, "rgb": d / f"{stem}r.png", "depth": d / f"{stem}d.tiff"}
            records.append(SampleRecord(id=stem, key=stem, files=files))
        return records

    def read(self, record: SampleRecord, depth: str | None) -> dict[str, Any]:
        f = record.files
        grasps, reasons = parse_cornell_rectangles(read_text(f["grasps"]), f["grasps"])
        image = read_rgb(f["rgb"])
        grasps = drop_implausible(grasps, reasons, image.shape)
        d = read_depth_tiff(f["depth"]) if depth is not None else None
        return {
            "image": image,
            "mask": rectangles_mask(grasps, image.shape[:2]),
            "grasps": grasps,
            "depth": d,
            "text": None,
            "meta": {
                "skipped": sum(reasons.values()),
                "skip_reasons": reasons,
                "mask_source": "grasp_rectangles",
            },
        }
