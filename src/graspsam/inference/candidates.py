"""Candidate grasp rectangles over an object mask, from the mask, a metric depth image and the focal length.

The one sampler behind both the simulator's annotator (:mod:`graspsam.sim.annotate`, which tries each
candidate physically) and the grasp reranker (:mod:`graspsam.inference.reranker`, which scores them with
a learned outcome model). A candidate:

* centre: a random mask pixel (a ``centroid_fraction`` of them the mask centroid);
* angle: a ``principal_fraction`` near the mask's minor axis (plus Gaussian noise), the rest uniform;
* the centre then moves to the middle of the mask's extent along the closing axis;
* opening: that extent plus a random ``margin`` (metres), capped at the gripper's maximum opening;
* jaw: the finger width in pixels.

Metric sizes become pixels through the depth at the centre (``pixels_per_metre``), so the depth must be
in metres along the optical axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from graspsam.structures.grasps import Grasps


@dataclass(frozen=True)
class CandidateConfig:
    centroid_fraction: float = 0.25
    principal_fraction: float = 0.5  # share of angles drawn near the minor axis
    angle_noise_deg: float = 12.0
    margin: tuple[float, float] = (0.01, 0.03)  # metres added to the object's extent
    max_opening: float = 0.14  # metres between the finger pads
    finger_width: float = 0.024  # metres across the closing axis: the rectangle's jaw


def principal_angle(mask: np.ndarray) -> float:
    """Image angle (package convention) of the mask's minor axis: closing across the object."""
    ys, xs = np.nonzero(mask)
    pts = np.stack([xs, ys], 1).astype(np.float64)
    pts -= pts.mean(0)
    cov = pts.T @ pts / max(len(pts), 1)
    _, evecs = np.linalg.eigh(cov)
    minor = evecs[:, 0]  # eigenvalues ascending: the smallest spread
    return float(math.atan2(-minor[1], minor[0]))


def extent_along(mask: np.ndarray, center: np.ndarray, angle: float, max_len: float) -> tuple[float, float]:
    """Extent (pixels) of the mask along the axis through ``center``, within ``max_len`` either side,
    and the offset of that extent's midpoint from ``center`` along the axis."""
    h, w = mask.shape
    axis = np.array([math.cos(angle), -math.sin(angle)])
    t = np.arange(-max_len, max_len + 0.5, 0.5)
    pts = center[None] + t[:, None] * axis[None]
    cols = np.floor(pts[:, 0]).astype(int)
    rows = np.floor(pts[:, 1]).astype(int)
    ok = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    inside = np.zeros(len(t), dtype=bool)
    inside[ok] = mask[rows[ok], cols[ok]]
    if not inside.any():
        return 0.0, 0.0
    lo, hi = float(t[inside].min()), float(t[inside].max())
    return hi - lo + 1.0, (hi + lo) / 2


def pixels_per_metre(depth: np.ndarray, focal: float, pixel: np.ndarray) -> float:
    """Image pixels per metre at ``pixel`` (x, y) for a focal length in pixels, from the depth there
    (0.7 m, about the camera's distance to the table, where the depth is missing)."""
    d = float(depth[min(int(pixel[1]), depth.shape[0] - 1), min(int(pixel[0]), depth.shape[1] - 1)])
    return focal / d if np.isfinite(d) and d > 0 else focal / 0.7


def sample_grasps_on_mask(
    mask: np.ndarray,
    depth: np.ndarray,
    focal: float,
    n: int,
    rng: np.random.Generator,
    config: CandidateConfig | None = None,
) -> Grasps:
    """``n`` candidate rectangles (image pixels) over ``mask`` (empty if the mask is)."""
    cfg = config or CandidateConfig()
    mask = np.asarray(mask, dtype=bool)
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return Grasps.empty()
    centroid = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
    if not mask[int(centroid[1]), int(centroid[0])]:  # a ring or crescent: snap to the nearest pixel
        k = np.argmin((xs + 0.5 - centroid[0]) ** 2 + (ys + 0.5 - centroid[1]) ** 2)
        centroid = np.array([xs[k] + 0.5, ys[k] + 0.5])
    minor = principal_angle(mask)
    centers, angles, widths, jaws = [], [], [], []
    for _ in range(n):
        if rng.random() < cfg.centroid_fraction:
            c = centroid
        else:
            k = rng.integers(len(xs))
            c = np.array([xs[k], ys[k]], dtype=np.float64) + rng.uniform(0, 1, 2)
        if rng.random() < cfg.principal_fraction:
            a = minor + math.radians(rng.normal(0.0, cfg.angle_noise_deg))
        else:
            a = rng.uniform(-math.pi / 2, math.pi / 2)
        px_per_m = pixels_per_metre(depth, focal, c)
        max_px = cfg.max_opening * px_per_m
        ext, mid = extent_along(mask, c, a, max_px)
        # Centre the fingers on the object's extent along the axis, not on the sampled pixel.
        c = c + mid * np.array([math.cos(a), -math.sin(a)])
        width = min(ext + rng.uniform(*cfg.margin) * px_per_m, max_px)
        centers.append(c)
        angles.append(a)
        widths.append(width)
        jaws.append(cfg.finger_width * px_per_m)
    return Grasps(np.array(centers), np.array(angles), np.array(widths), np.array(jaws), 1.0)


def fit_to_mask(grasps: Grasps, mask: np.ndarray, depth: np.ndarray, focal: float,
                clearance: float = 0.02, max_opening: float = 0.14) -> Grasps:
    """Each grasp moved along its closing axis to the middle of the mask's extent there and opened to
    that extent plus ``clearance`` metres (capped at ``max_opening``); a grasp whose axis misses the
    mask is kept as it is."""
    mask = np.asarray(mask, dtype=bool)
    centers, widths = grasps.center.copy(), grasps.width.copy()
    for k in range(len(grasps)):
        c, a = centers[k], float(grasps.angle[k])
        px_per_m = pixels_per_metre(depth, focal, c)
        extent, mid = extent_along(mask, c, a, max_opening * px_per_m)
        if extent <= 0:
            continue
        centers[k] = c + mid * np.array([math.cos(a), -math.sin(a)])
        widths[k] = min(extent + clearance * px_per_m, max_opening * px_per_m)
    return Grasps(centers, grasps.angle.copy(), widths, grasps.jaw.copy(), grasps.quality.copy())
