"""Grasp maps <-> grasps: the training targets, and decoding model outputs into ranked grasps.

**Targets** (:func:`draw_grasp_maps`), the GG-CNN convention every generative grasp model uses:
for each ground-truth rectangle, in order (later ones overwrite earlier ones), the *centre third*
of the rectangle — same centre, angle and jaw, one third of the opening along the grasp axis — is
filled with quality 1, the rectangle's angle and its full opening. Outside, quality 0, angle 0
(so cos 2θ = 1, sin 2θ = 0) and width 0. The width channel is ``clip(opening_px / width_scale, 0,
1)`` with the opening measured in *input* pixels, so a map at stride 4 stores the same numbers as
one at stride 1 (``width_scale`` is stored with the model config, 512 for a 1024 input).

Where rectangles overlap, ``overlap="last"`` (GG-CNN's) keeps the last one in file order;
``overlap="narrowest"`` draws them widest first, so each pixel keeps the narrowest grasp covering it.
An object usually has positives across its short axis *and* wide ones along its long axis; file order
mixes the two at random, and a regression trained on that mix predicts their average: an angle and
opening that neither positive had.

**Decoding** (:func:`decode_grasp_maps`) follows the field's post-processing (GG-CNN's
``post_process_output`` + ``detect_grasps``, used by GraspSAM's ``eval.py``), in torch and batched:
Gaussian smoothing (σ 2 on quality, 2 on the angle, 1 on the width; ``scipy.ndimage`` 'nearest'
borders, truncated at 4σ), then ``skimage.feature.peak_local_max(q, min_distance=20,
threshold_abs=0.2, exclude_border=True, num_peaks=top_k)``: a peak is a pixel equal to the maximum
of its (2·20+1)² neighbourhood, strictly above 0.2, at least 20 px from the border, greedily spaced
by at least 20 px (Chebyshev) in decreasing quality. Each peak gives a grasp with the smoothed
angle and width there, jaw = width / 2 (the field's rule: the jaw is not predicted).

One deliberate difference: by default the angle is smoothed as the vector (cos 2θ, sin 2θ) and
converted afterwards (``angle_smoothing="vector"``). The reference blurs the angle map itself, which
averages +89° and -89° into 0°; ``angle_smoothing="angle"`` reproduces that.

Only what can change the answer is computed: the quality blur (exact, blocked Toeplitz matmuls)
covers just the region where the smoothed map can pass the threshold, peaks are verified against
their window best-first until ``top_k`` are accepted, and angle/width are smoothed at the peaks only.
The results equal scikit-image's (``tests/test_metric_skimage_crosscheck.py``).

Map pixel (i, j) samples the input point ``x = (j + 0.5) * stride - 0.5``, ``y = (i + 0.5) * stride
- 0.5`` (the centre of the input pixels it covers), in the (x, y) pixel convention of
:mod:`graspsam.structures.grasps`; all distances above are in map pixels.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from graspsam.structures.grasps import Grasps
from graspsam.structures.map_filters import border_width, hot_region, peaks_of_one_map, smoothed_at

MAP_NAMES = ("quality", "angle_cos", "angle_sin", "width")
MAP_OVERLAPS = ("last", "narrowest")


@dataclass
class GraspMaps:
    """Four (H, W) float32 maps: ``quality`` in [0, 1], ``angle_cos`` = cos 2θ, ``angle_sin`` = sin 2θ,
    ``width`` = opening / width_scale in [0, 1]."""

    quality: np.ndarray
    angle_cos: np.ndarray
    angle_sin: np.ndarray
    width: np.ndarray

    def as_tensors(self) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(np.ascontiguousarray(getattr(self, k))) for k in MAP_NAMES}

    def stacked(self) -> np.ndarray:
        """(4, H, W) in the order of :data:`MAP_NAMES`."""
        return np.stack([getattr(self, k) for k in MAP_NAMES])


def _filled_regions(
    grasps: Grasps, shape: tuple[int, int], width_scale: float, stride: float, fraction: float, overlap: str
) -> Iterator[tuple[int, tuple[slice, slice], np.ndarray]]:
    """``(index, slices, inside)`` of each rectangle's filled part on the map, in drawing order (later
    ones overwrite earlier ones; ``overlap``, module docstring); rectangles off the map are skipped.
    ``inside`` is a boolean mask over the bounding box ``slices``. Checks the arguments."""
    h, w = int(shape[0]), int(shape[1])
    if h <= 0 or w <= 0:
        raise ValueError(f"map shape must be positive, got {shape}")
    if width_scale <= 0:
        raise ValueError(f"width_scale must be positive, got {width_scale}")
    if overlap not in MAP_OVERLAPS:
        raise ValueError(f"overlap must be one of {MAP_OVERLAPS}, got {overlap!r}")
    # Work in map pixels: centre of map pixel j is input x = (j + 0.5) * stride - 0.5.
    centers = (grasps.center + 0.5) / stride - 0.5
    half_lens = grasps.width * fraction / 2 / stride
    half_jaws = grasps.jaw / 2 / stride
    # Stable, so equal openings keep their file order.
    order = np.argsort(-grasps.width, kind="stable") if overlap == "narrowest" else range(len(grasps))
    for k in order:
        (cx, cy), (ax, ay), half_len, half_jaw = centers[k], grasps.axis[k], half_lens[k], half_jaws[k]
        ext_x = abs(ax) * half_len + abs(ay) * half_jaw
        ext_y = abs(ay) * half_len + abs(ax) * half_jaw
        x0, x1 = max(0, int(np.ceil(cx - ext_x - 1e-9))), min(w - 1, int(np.floor(cx + ext_x + 1e-9)))
        y0, y1 = max(0, int(np.ceil(cy - ext_y - 1e-9))), min(h - 1, int(np.floor(cy + ext_y + 1e-9)))
        if x1 < x0 or y1 < y0:
            continue
        yy, xx = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
        dx, dy = xx - cx, yy - cy
        along = dx * ax + dy * ay
        across = -dx * ay + dy * ax
        inside = (np.abs(along) <= half_len + 1e-6) & (np.abs(across) <= half_jaw + 1e-6)
        yield int(k), (slice(y0, y1 + 1), slice(x0, x1 + 1)), inside


def _outside(mask: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray | None:
    """The map pixels outside the object ``mask`` (None without one), shape-checked."""
    if mask is None:
        return None
    m = np.asarray(mask, bool)
    if m.shape != tuple(shape):
        raise ValueError(f"mask shape {m.shape} does not match the map shape {tuple(shape)}")
    return ~m


def draw_grasp_maps(
    grasps: Grasps,
    shape: tuple[int, int],
    *,
    width_scale: float,
    stride: float = 1.0,
    mask: np.ndarray | None = None,
    fraction: float = 1.0 / 3.0,
    overlap: str = "last",
) -> GraspMaps:
    """Training targets at ``shape`` = (H, W) map pixels from grasps in input pixels.

    ``stride`` is input pixels per map pixel (4 for GraspSAM's S/4 outputs). ``mask`` (H, W) bool, in
    map pixels, zeroes the targets outside the object as GraspSAM's ``grasp_map_split`` does.
    ``fraction`` is the filled part of the opening (the field's centre third). ``overlap``: which
    rectangle a pixel covered by several keeps (module docstring).
    """
    h, w = int(shape[0]), int(shape[1])
    regions = list(_filled_regions(grasps, (h, w), width_scale, stride, fraction, overlap))
    outside = _outside(mask, (h, w))
    q = np.zeros((h, w), np.float32)
    ang = np.zeros((h, w), np.float32)
    wid = np.zeros((h, w), np.float32)
    for k, sl, inside in regions:
        q[sl][inside] = 1.0
        ang[sl][inside] = grasps.angle[k]
        wid[sl][inside] = grasps.width[k]
    maps = GraspMaps(
        quality=q,
        angle_cos=np.cos(2 * ang).astype(np.float32),
        angle_sin=np.sin(2 * ang).astype(np.float32),
        width=(np.clip(wid, 0.0, width_scale) / width_scale).astype(np.float32),
    )
    if outside is not None:
        maps.quality[outside] = 0.0
        maps.angle_cos[outside] = 1.0
        maps.angle_sin[outside] = 0.0
        maps.width[outside] = 0.0
    return maps


# --- decoding -----------------------------------------------------------------------------------


def _as_maps(x: Any, name: str) -> torch.Tensor:
    t = torch.as_tensor(x)
    if t.ndim < 2:
        raise ValueError(f"{name} must have shape (..., H, W), got {tuple(t.shape)}")
    return t.float()


def decode_grasp_maps(
    quality: Any,
    angle_cos: Any,
    angle_sin: Any,
    width: Any,
    *,
    width_scale: float,
    top_k: int = 1,
    stride: float = 1.0,
    sigma_quality: float = 2.0,
    sigma_angle: float = 2.0,
    sigma_width: float = 1.0,
    min_distance: int = 20,
    threshold: float = 0.2,
    exclude_border: bool | int = True,
    angle_smoothing: str = "vector",
    map_step: int = 1,
) -> list[Grasps]:
    """Ranked grasps from maps of shape ``(..., H, W)`` (tensors or arrays): one ``Grasps`` per map.

    Returns a flat list over the leading dimensions (e.g. ``B * P`` for GraspSAM's ``[B, P, h, w]``),
    each in input pixels (map pixels times ``stride``), best quality first, at most ``top_k``. A map
    without a peak above ``threshold`` gives an empty ``Grasps``.

    ``map_step > 1``: the angle and width maps are given at ``1 / map_step`` of the quality map's
    resolution and stand for their nearest-neighbour upsampling (the same grasps as upsampling them
    first; they are only read around the peaks, so the large maps are never built).
    """
    if angle_smoothing not in ("vector", "angle"):
        raise ValueError(f"angle_smoothing must be 'vector' or 'angle', got {angle_smoothing!r}")
    if top_k < 1:
        raise ValueError(f"top_k must be >= 1, got {top_k}")
    if isinstance(map_step, bool) or not isinstance(map_step, int) or map_step < 1:
        raise ValueError(f"map_step must be an integer >= 1, got {map_step!r}")
    maps = [_as_maps(m, n) for m, n in zip((quality, angle_cos, angle_sin, width), MAP_NAMES)]
    shape = maps[0].shape
    for m, n in zip(maps[1:], MAP_NAMES[1:]):
        if (*m.shape[:-2], m.shape[-2] * map_step, m.shape[-1] * map_step) != tuple(shape):
            scaled = "" if map_step == 1 else f" (x {map_step})"
            raise ValueError(f"{n} has shape {tuple(m.shape)}{scaled}, quality has {tuple(shape)}")
    h, w = shape[-2:]
    q = maps[0].reshape(-1, h, w)
    c, s, wd = (m.reshape(-1, h // map_step, w // map_step) for m in maps[1:])
    with torch.no_grad():
        md = int(min_distance)
        border = border_width(md, exclude_border)
        out = []
        for b in range(q.shape[0]):
            qb = q[b]
            region = hot_region(qb, sigma_quality, threshold)
            if region is None:
                out.append(Grasps.empty())
                continue
            qs, oy, ox = region
            allowed = (border - oy, h - border - oy, border - ox, w - border - ox)
            rc_local = peaks_of_one_map(qs, md, threshold, allowed, top_k)
            if len(rc_local) == 0:
                out.append(Grasps.empty())
                continue
            peak_q = qs[rc_local[:, 0], rc_local[:, 1]]
            rc = rc_local + torch.tensor([oy, ox], device=rc_local.device)
            rows, cols = rc[:, 0], rc[:, 1]
            if angle_smoothing == "vector":
                cs = smoothed_at(c[b], rows, cols, sigma_angle, map_step)
                sn = smoothed_at(s[b], rows, cols, sigma_angle, map_step)
                ang = 0.5 * torch.atan2(sn, cs)
            else:
                ang = smoothed_at(0.5 * torch.atan2(s[b], c[b]), rows, cols, sigma_angle, map_step)
            wpx = smoothed_at(wd[b], rows, cols, sigma_width, map_step) * width_scale
            centers = (torch.stack([cols, rows], dim=1).double() + 0.5) * stride - 0.5
            wnp = wpx.clamp(min=0).double().cpu().numpy()
            out.append(
                Grasps(
                    centers.cpu().numpy(),
                    ang.double().cpu().numpy(),
                    wnp,
                    wnp / 2,
                    peak_q.clamp(0, 1).double().cpu().numpy(),
                )
            )
    return out


