"""Polygons on the pixel grid: which integer pixels a polygon fills, as ``skimage.draw.polygon`` decides.

Shared by the rasterised rectangle IoU (:mod:`graspsam.evaluation.iou`) and the Cornell loader, which
fills each labelled rectangle to build the object's mask.
"""

from __future__ import annotations

import numpy as np

__all__ = ["rasterize_polygon"]


def rasterize_polygon(poly: np.ndarray, include_boundary: bool = True,
                      window: tuple[int, int, int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixels (rows, cols) filled for ``poly`` (K, 2) (x, y), as ``skimage.draw.polygon`` fills.

    A pixel (r, c) is filled when the point (x=c, y=r) is inside the polygon. scikit-image >= 0.19
    (O'Rourke's crossing test) also fills points on an edge or a vertex (``include_boundary=True``,
    the default); older releases, which the GG-CNN code was written against, used the half-open
    even-odd rule (``False``). The bounding box starts at row/col 0, so negative coordinates are
    dropped, as in the reference. ``window`` (r0, r1, c0, c1), inclusive, fills only the pixels inside it.
    """
    poly = np.asarray(poly, dtype=np.float64)
    xs, ys = poly[:, 0], poly[:, 1]
    r0, r1 = int(max(0.0, ys.min())), int(np.ceil(ys.max()))
    c0, c1 = int(max(0.0, xs.min())), int(np.ceil(xs.max()))
    if window is not None:
        r0, r1, c0, c1 = max(r0, window[0]), min(r1, window[1]), max(c0, window[2]), min(c1, window[3])
    if r1 < r0 or c1 < c0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    rr, cc = np.mgrid[r0 : r1 + 1, c0 : c1 + 1]
    y = rr.astype(np.float64)[..., None]
    x = cc.astype(np.float64)[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):
        if include_boundary:
            x0, y0 = xs - x, ys - y  # vertex i relative to the point
            x1, y1 = np.roll(xs, 1) - x, np.roll(ys, 1) - y  # vertex i - 1
            vertex = ((np.abs(x0) < 1e-12) & (np.abs(y0) < 1e-12)).any(axis=-1)
            cross = (x0 * y1 - x1 * y0) / (y1 - y0)
            right = (((y0 > 0) != (y1 > 0)) & (cross > 0)).sum(axis=-1) % 2
            left = (((y0 < 0) != (y1 < 0)) & (cross < 0)).sum(axis=-1) % 2
            inside = vertex | (right != left) | (right == 1)
        else:
            xi, yi = xs, ys
            xj, yj = np.roll(xs, 1), np.roll(ys, 1)
            straddle = ((yi <= y) & (y < yj)) | ((yj <= y) & (y < yi))
            x_cross = (xj - xi) * (y - yi) / (yj - yi) + xi
            inside = (np.sum(straddle & (x < x_cross), axis=-1) % 2).astype(bool)
    return rr[inside], cc[inside]
