"""Rotated-rectangle IoU, exact and rasterised.

Two variants, because the literature uses both:

* :func:`rect_iou_exact` — the exact area of intersection of two convex quadrilaterals over the area
  of their union (what Det-Seg-Refine computes with Shapely). Vectorised over all pairs.
* :func:`rect_iou_raster` — the GG-CNN lineage's rasterised IoU that every generative grasp paper
  (GG-CNN, GR-ConvNet, Grasp-Anything, GraspSAM) reports: both polygons are filled on an integer
  pixel grid (a pixel counts when its integer (x, y) lies inside or on the polygon, as
  ``skimage.draw.polygon`` decides), pixels at negative rows or columns are dropped
  (``skimage.draw.polygon`` clips its bounding box at 0, so a rectangle sticking out of the
  top/left edge is truncated), and IoU = |A and B| / |A or B| on that grid. Small rectangles differ
  from the exact IoU by 1-2 points.

Corners are ``(..., 4, 2)`` in (x, y) pixels, either orientation, as ``Grasps.corners`` gives.
"""

from __future__ import annotations

import numpy as np

from graspsam.structures.polygons import rasterize_polygon

_EPS = 1e-9


def _polygon_area(poly: np.ndarray) -> np.ndarray:
    """Absolute shoelace area of ``(..., K, 2)`` closed polygons."""
    x, y = poly[..., 0], poly[..., 1]
    return 0.5 * np.abs(np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1))


def _ccw(quads: np.ndarray) -> np.ndarray:
    """Reorder ``(N, 4, 2)`` quads counter-clockwise in the (x, y) frame (positive signed area)."""
    x, y = quads[..., 0], quads[..., 1]
    signed = np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1)
    out = quads.copy()
    flip = signed < 0
    out[flip] = out[flip][:, ::-1]
    return out


def _inside(points: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Whether ``points`` (P, K, 2) lie inside (or on) CCW ``quads`` (P, 4, 2): (P, K) bool."""
    a = quads
    b = np.roll(quads, -1, axis=1)
    edge = (b - a)[:, None]  # P, 1, 4, 2
    rel = points[:, :, None] - a[:, None]  # P, K, 4, 2
    cross = edge[..., 0] * rel[..., 1] - edge[..., 1] * rel[..., 0]
    scale = np.linalg.norm(edge, axis=-1) + _EPS
    return (cross / scale >= -1e-7).all(axis=-1)


def _intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact area of intersection of paired CCW convex quads ``a``, ``b`` (P, 4, 2).

    The intersection of two convex polygons is the convex hull of the vertices of each inside the
    other plus the edge-edge crossings; sorting those candidates by angle around their centroid and
    applying the shoelace formula gives its area. Invalid candidates are replaced by the first valid
    one, which adds only zero-length edges, so every pair is processed with the same array shapes.
    """
    p = len(a)
    if p == 0:
        return np.zeros(0)
    a0, a1 = a, np.roll(a, -1, axis=1)
    b0, b1 = b, np.roll(b, -1, axis=1)
    da = (a1 - a0)[:, :, None]  # P, 4, 1, 2
    db = (b1 - b0)[:, None]  # P, 1, 4, 2
    diff = b0[:, None] - a0[:, :, None]  # P, 4, 4, 2
    denom = da[..., 0] * db[..., 1] - da[..., 1] * db[..., 0]
    safe = np.where(np.abs(denom) < _EPS, 1.0, denom)
    t = (diff[..., 0] * db[..., 1] - diff[..., 1] * db[..., 0]) / safe
    u = (diff[..., 0] * da[..., 1] - diff[..., 1] * da[..., 0]) / safe
    cross_ok = (np.abs(denom) >= _EPS) & (t >= -1e-9) & (t <= 1 + 1e-9) & (u >= -1e-9) & (u <= 1 + 1e-9)
    cross_pts = (a0[:, :, None] + t[..., None] * da).reshape(p, 16, 2)
    pts = np.concatenate([a, b, cross_pts], axis=1)  # P, 24, 2
    valid = np.concatenate([_inside(a, b), _inside(b, a), cross_ok.reshape(p, 16)], axis=1)
    count = valid.sum(axis=1)
    w = valid.astype(np.float64)
    centroid = (pts * w[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    rel = pts - centroid[:, None]
    ang = np.where(valid, np.arctan2(rel[..., 1], rel[..., 0]), np.inf)
    order = np.argsort(ang, axis=1, kind="stable")
    pts = np.take_along_axis(pts, order[..., None], axis=1)
    valid = np.take_along_axis(valid, order, axis=1)
    pts = np.where(valid[..., None], pts, pts[:, :1])
    area = _polygon_area(pts)
    return np.where(count >= 3, area, 0.0)


def rect_iou_exact(a: np.ndarray, b: np.ndarray, pairwise: bool = True) -> np.ndarray:
    """Exact IoU of rectangles ``a`` (N, 4, 2) and ``b`` (M, 4, 2).

    ``pairwise=True`` gives the (N, M) matrix; ``False`` pairs them elementwise (N == M) -> (N,).
    """
    a = _check_quads(a, "a")
    b = _check_quads(b, "b")
    if pairwise:
        n, m = len(a), len(b)
        aa = np.repeat(a, m, axis=0)
        bb = np.tile(b, (n, 1, 1))
    else:
        if len(a) != len(b):
            raise ValueError(f"elementwise IoU needs equal counts, got {len(a)} and {len(b)}")
        aa, bb = a, b
    aa, bb = _ccw(aa), _ccw(bb)
    inter = _intersection_area(aa, bb)
    union = _polygon_area(aa) + _polygon_area(bb) - inter
    iou = np.where(union > _EPS, inter / np.maximum(union, _EPS), 0.0)
    return iou.reshape(len(a), len(b)) if pairwise else iou


def _check_quads(q: np.ndarray, name: str) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim == 2 and q.shape == (4, 2):
        q = q[None]
    if q.ndim != 3 or q.shape[1:] != (4, 2):
        raise ValueError(f"{name}: rectangles must have shape (N, 4, 2), got {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError(f"{name}: rectangle corners contain NaN or infinite values")
    return q


def rect_iou_raster(
    a: np.ndarray, b: np.ndarray, pairwise: bool = True, include_boundary: bool = True
) -> np.ndarray:
    """The field's rasterised IoU of rectangles ``a`` (N, 4, 2) and ``b`` (M, 4, 2); see module doc.

    ``include_boundary`` selects scikit-image's fill rule (see :func:`rasterize_polygon`).
    """
    a = _check_quads(a, "a")
    b = _check_quads(b, "b")
    if not pairwise and len(a) != len(b):
        raise ValueError(f"elementwise IoU needs equal counts, got {len(a)} and {len(b)}")
    # A rectangle far larger than any image (a diverging model's opening) would need a canvas of
    # terabytes; its IoU with anything is then its intersection (filled only where the other one is)
    # over its geometric area, which its pixel count matches to within its perimeter.
    huge_a = [_bbox_pixels(q) > HUGE_PIXELS for q in a]
    huge_b = [_bbox_pixels(q) > HUGE_PIXELS for q in b]
    if any(huge_a) or any(huge_b):
        return _iou_with_huge(a, b, huge_a, huge_b, pairwise, include_boundary)
    # Flat pixel sets: the canvas width only has to exceed every column index.
    cols = max([int(np.ceil(q[..., 0].max())) + 2 for q in (a, b) if len(q)] + [1])
    sa = [_flat(rasterize_polygon(q, include_boundary), cols) for q in a]
    sb = [_flat(rasterize_polygon(q, include_boundary), cols) for q in b]

    if pairwise:
        out = np.zeros((len(a), len(b)))
        for i, p in enumerate(sa):
            for j, q in enumerate(sb):
                out[i, j] = _set_iou(p, q)
        return out
    return np.array([_set_iou(p, q) for p, q in zip(sa, sb)])


HUGE_PIXELS = 1 << 24  # bounding-box pixels (a 4096 x 4096 image) above which a rectangle is not filled


def _set_iou(p: np.ndarray, q: np.ndarray) -> float:
    if len(p) == 0 and len(q) == 0:
        return 0.0
    inter = len(np.intersect1d(p, q, assume_unique=True))
    union = len(p) + len(q) - inter
    return inter / union if union else 0.0


def _bbox_pixels(q: np.ndarray) -> float:
    lo, hi = np.maximum(q.min(axis=0), 0.0), np.maximum(q.max(axis=0), 0.0)
    return float(np.prod(hi - lo + 1))


def _iou_with_huge(a: np.ndarray, b: np.ndarray, huge_a: list[bool], huge_b: list[bool], pairwise: bool,
                   include_boundary: bool) -> np.ndarray:
    def window(q: np.ndarray) -> tuple[int, int, int, int]:
        return (int(max(0.0, q[:, 1].min())), int(np.ceil(q[:, 1].max())),
                int(max(0.0, q[:, 0].min())), int(np.ceil(q[:, 0].max())))

    def area(q: np.ndarray, huge: bool) -> float:
        if huge:  # the part at x, y >= 0: pixels at negative coordinates are dropped when filling
            poly = _clip_half_plane(_clip_half_plane(q, 0), 1)
            if len(poly) < 3:
                return 0.0
            x, y = poly[:, 0], poly[:, 1]
            return 0.5 * abs(float(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))))
        return float(len(rasterize_polygon(q, include_boundary)[0]))

    def one(p: np.ndarray, hp: bool, q: np.ndarray, hq: bool) -> float:
        if hp and hq:  # both larger than any image: they never come from one scene's ground truth
            return 0.0
        small, big = (q, p) if hp else (p, q)
        rr, cc = rasterize_polygon(small, include_boundary)
        cols = int(np.ceil(small[:, 0].max())) + 2
        inside = rasterize_polygon(big, include_boundary, window=window(small))
        inter = len(np.intersect1d(np.sort(rr * cols + cc), np.sort(inside[0] * cols + inside[1]),
                                   assume_unique=True))
        union = area(p, hp) + area(q, hq) - inter
        return inter / union if union > 0 else 0.0

    if pairwise:
        return np.array([[one(p, hp, q, hq) for q, hq in zip(b, huge_b)] for p, hp in zip(a, huge_a)])
    return np.array([one(p, hp, q, hq) for p, hp, q, hq in zip(a, huge_a, b, huge_b)])


def _clip_half_plane(poly: np.ndarray, axis: int) -> np.ndarray:
    """``poly`` (K, 2) clipped to coordinate ``axis`` >= 0 (Sutherland-Hodgman, one edge)."""
    out = []
    for i in range(len(poly)):
        cur, prev = poly[i], poly[i - 1]
        if cur[axis] >= 0:
            if prev[axis] < 0:
                out.append(prev + (cur - prev) * (-prev[axis] / (cur[axis] - prev[axis])))
            out.append(cur)
        elif prev[axis] >= 0:
            out.append(prev + (cur - prev) * (-prev[axis] / (cur[axis] - prev[axis])))
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def _flat(rc: tuple[np.ndarray, np.ndarray], cols: int) -> np.ndarray:
    return np.sort(rc[0] * cols + rc[1])
