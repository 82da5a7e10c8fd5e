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

**Per-angle targets** (:func:`draw_angle_bin_maps`, for a model whose angle bins carry their own
quality, ``GraspSAMConfig.angle_quality``): the same centre thirds, drawn into every angle bin within a
tolerance of the rectangle's angle, so a pixel that rectangles at several angles cover keeps all of
them, each with its own opening.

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
    ``inside`` is a boolean mask over the bounding box ``slices``. Checks the arguments both target
    drawers share."""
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


ANGLE_BIN_TOLERANCE = 1.0  # in bins: a positive labels every bin whose centre lies this close to its angle


def draw_angle_bin_maps(
    grasps: Grasps,
    shape: tuple[int, int],
    bins: int,
    *,
    width_scale: float,
    stride: float = 1.0,
    mask: np.ndarray | None = None,
    fraction: float = 1.0 / 3.0,
    overlap: str = "last",
    tolerance: float = ANGLE_BIN_TOLERANCE,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-angle targets ``(quality, width)``, each ``(bins, H, W)`` float32, for a model whose angle bins
    carry their own grasp quality (``GraspSAMConfig.angle_quality``).

    Bin ``k`` covers angles around ``-pi/2 + (k + 0.5) * pi / bins`` (the decoder's bins). Each rectangle
    fills its centre third (as :func:`draw_grasp_maps`) in every bin whose centre is within
    ``tolerance`` bins of its angle, modulo pi: 2 or 3 bins at tolerance 1. Where rectangles of one bin
    overlap, ``overlap`` picks the opening as in :func:`draw_grasp_maps`. A pixel that two positives at
    different angles cover keeps both: the target is a set of valid angles, not one of them.
    """
    h, w = int(shape[0]), int(shape[1])
    if isinstance(bins, bool) or not isinstance(bins, int) or bins < 2:
        raise ValueError(f"bins must be an integer >= 2, got {bins!r}")
    if not tolerance >= 0.5:
        # Below half a bin an angle midway between two centres would label no bin at all.
        raise ValueError(f"tolerance must be >= 0.5 bins, got {tolerance}")
    regions = list(_filled_regions(grasps, (h, w), width_scale, stride, fraction, overlap))
    outside = _outside(mask, (h, w))
    q = np.zeros((bins, h, w), np.float32)
    wid = np.zeros((bins, h, w), np.float32)
    bin_pos = (np.asarray(grasps.angle, np.float64) + np.pi / 2) / (np.pi / bins) - 0.5
    k = np.arange(bins)
    opening = np.clip(grasps.width, 0.0, width_scale) / width_scale
    for i, (sy, sx), inside in regions:
        near = np.abs(np.remainder(k - bin_pos[i] + bins / 2, bins) - bins / 2) <= tolerance + 1e-9
        for b in np.flatnonzero(near):
            q[b, sy, sx][inside] = 1.0
            wid[b, sy, sx][inside] = opening[i]
    if outside is not None:
        q[:, outside] = 0.0
        wid[:, outside] = 0.0
    return q, wid

# --- decoding -----------------------------------------------------------------------------------


def _gaussian_kernel(sigma: float, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    radius = int(4.0 * sigma + 0.5)  # scipy.ndimage's truncate=4.0
    x = torch.arange(-radius, radius + 1, device=device, dtype=torch.float64)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return (k / k.sum()).to(dtype)


def _edge_padded(x: torch.Tensor, r: int, dim: int) -> torch.Tensor:
    """``x`` with its end values repeated r times on both sides of ``dim`` (-1 or -2): 'nearest'.

    Filled by hand: ``F.pad(mode='replicate')`` costs more than the whole blur on CPU.
    """
    n = x.shape[dim]
    shape = list(x.shape)
    shape[dim] += 2 * r
    buf = x.new_empty(shape)
    buf.narrow(dim, r, n).copy_(x)
    if r:
        buf.narrow(dim, 0, r).copy_(x.narrow(dim, 0, 1).expand_as(buf.narrow(dim, 0, r)))
        buf.narrow(dim, r + n, r).copy_(x.narrow(dim, n - 1, 1).expand_as(buf.narrow(dim, 0, r)))
    return buf


def _toeplitz(k: torch.Tensor, block: int) -> torch.Tensor:
    """(block + 2r, block) matrix whose column j is the kernel placed at rows j .. j + 2r."""
    r = (len(k) - 1) // 2
    t = k.new_zeros((block + 2 * r, block))
    idx = torch.arange(block, device=k.device)
    for i in range(2 * r + 1):
        t[idx + i, idx] = k[i]
    return t


_BLUR_BLOCK = 32


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of ``(N, H, W)`` with 'nearest' borders, like ``skimage.filters.gaussian``
    (``scipy.ndimage.gaussian_filter``, truncated at 4σ).

    Each pass is one matmul of overlapping 32-px blocks (strided views, no copies) with a small
    Toeplitz matrix of the kernel: on CPU this is several times faster than a single-channel
    ``conv2d``, and exact.
    """
    if sigma <= 0:
        return x
    if x.ndim != 3:
        raise ValueError(f"expected (N, H, W), got shape {tuple(x.shape)}")
    k = _gaussian_kernel(sigma, x.device, x.dtype)
    r = (len(k) - 1) // 2
    b = _BLUR_BLOCK
    t = _toeplitz(k, b)
    n, h, w = x.shape
    # Along x: pad to whole blocks plus r each side by repeating the edge values ('nearest').
    nbw = -(-w // b)
    w2 = nbw * b + 2 * r
    p = x.new_empty((n, h, w2))
    p[..., r : r + w] = x
    p[..., :r] = x[..., :1]
    p[..., r + w :] = x[..., -1:]
    blocks = p.as_strided((n, h, nbw, b + 2 * r), (h * w2, w2, b, 1))
    y = torch.matmul(blocks, t).reshape(n, h, nbw * b)
    # Along y, the same with row blocks.
    nbh = -(-h // b)
    h2 = nbh * b + 2 * r
    q = x.new_empty((n, h2, w))
    q[:, r : r + h] = y[..., :w]
    q[:, :r] = y[:, :1, :w]
    q[:, r + h :] = y[:, h - 1 : h, :w]
    blocks = q.as_strided((n, nbh, b + 2 * r, w), (h2 * w, b * w, w, 1))
    return torch.matmul(t.t(), blocks).reshape(n, nbh * b, w)[:, :h]


def _max_1d(x: torch.Tensor, radius: int, dim: int) -> torch.Tensor:
    """Centred running max along ``dim``, window 2r+1 clipped at the ends, by doubling.

    Repeating the end values does not change a clipped window's max, so the edge-padded buffer
    gives the clipped ('nearest') result.
    """
    win = 2 * radius + 1
    m = _edge_padded(x, radius, dim)
    span = 1
    while 2 * span <= win:
        n = m.shape[dim] - span
        m = torch.maximum(m.narrow(dim, 0, n), m.narrow(dim, span, n))
        span *= 2
    rest = win - span
    if rest:
        n = m.shape[dim] - rest
        m = torch.maximum(m.narrow(dim, 0, n), m.narrow(dim, rest, n))
    return m


def max_filter(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Max over the (2r+1)² window of ``(..., H, W)`` clipped at the border ('nearest' equivalent)."""
    return _max_1d(_max_1d(x, radius, -1), radius, -2)


def _smoothed_at(x: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, sigma: float) -> torch.Tensor:
    """Values of ``gaussian_blur(x[None], sigma)`` at (rows, cols) of the (H, W) map ``x`` only."""
    if sigma <= 0:
        return x[rows, cols]
    k = _gaussian_kernel(sigma, x.device, x.dtype)
    r = (len(k) - 1) // 2
    off = torch.arange(-r, r + 1, device=x.device)
    h, w = x.shape
    rr = (rows[:, None] + off[None]).clamp(0, h - 1)  # P, K
    cc = (cols[:, None] + off[None]).clamp(0, w - 1)
    win = x[rr[:, :, None], cc[:, None, :]]  # P, K, K
    return torch.einsum("pij,i,j->p", win, k, k)


def _window_is_max(qs: torch.Tensor, idx: torch.Tensor, md: int) -> torch.Tensor:
    """For flat indices ``idx`` of ``qs``, whether each equals the max of its clipped (2md+1)² window.

    Indices are clamped to the map, which repeats edge pixels inside the window: that cannot change
    its maximum, so this is the clipped window ('nearest' mode) without padding the map.
    """
    h, w = qs.shape
    off = torch.arange(-md, md + 1, device=qs.device)
    rows, cols = idx // w, idx % w
    ok = torch.empty(len(idx), dtype=torch.bool, device=qs.device)
    for s in range(0, len(idx), 128):
        rr = (rows[s : s + 128, None] + off[None]).clamp(0, h - 1)
        cc = (cols[s : s + 128, None] + off[None]).clamp(0, w - 1)
        win = qs[rr[:, :, None], cc[:, None, :]]
        ok[s : s + 128] = win.flatten(1).max(dim=1).values <= qs[rows[s : s + 128], cols[s : s + 128]]
    return ok


def _peaks_one(
    qs: torch.Tensor, md: int, threshold: float, allowed: tuple[int, int, int, int], num_peaks: int
) -> torch.Tensor:
    """Peaks of one map; ``allowed`` = (row_lo, row_hi, col_lo, col_hi) is where peaks may lie.

    skimage's result is the greedy pass, in decreasing value (ties in row-major order), over the
    pixels that equal their window maximum. Only the first ``num_peaks`` accepted matter, so
    candidates are taken best-first in growing batches and only those are checked against their
    window: no full-size (2md+1)² max filter is needed.
    """
    qs = qs.contiguous()
    h, w = qs.shape
    empty = torch.zeros((0, 2), dtype=torch.long, device=qs.device)
    r_lo, r_hi, c_lo, c_hi = max(0, allowed[0]), min(h, allowed[1]), max(0, allowed[2]), min(w, allowed[3])
    if r_hi <= r_lo or c_hi <= c_lo:
        return empty
    cand = torch.zeros((h, w), dtype=torch.bool, device=qs.device)
    cand[r_lo:r_hi, c_lo:c_hi] = qs[r_lo:r_hi, c_lo:c_hi] > threshold
    if md >= 1:
        # A window maximum is >= its 4 neighbours: a cheap filter before the exact window test.
        cand[:, 1:] &= qs[:, 1:] >= qs[:, :-1]
        cand[:, :-1] &= qs[:, :-1] >= qs[:, 1:]
        cand[1:] &= qs[1:] >= qs[:-1]
        cand[:-1] &= qs[:-1] >= qs[1:]
    idx = torch.nonzero(cand.view(-1)).flatten()  # row-major order
    if len(idx) == 0:
        return empty
    vals = qs.view(-1)[idx]
    keep: list[torch.Tensor] = []
    batch = max(32, 8 * num_peaks)
    pool = torch.ones(len(idx), dtype=torch.bool, device=qs.device)
    while len(keep) < num_peaks and bool(pool.any()):
        live = torch.nonzero(pool).flatten()
        m = min(len(live), batch)
        cut = torch.topk(vals[live], m, sorted=True).values[-1]
        sel = live[vals[live] >= cut]  # every candidate tied with the cut, still row-major
        pool[sel] = False
        sel = sel[torch.sort(-vals[sel], stable=True).indices]
        if md >= 1:
            sel = sel[_window_is_max(qs, idx[sel], md)]
        for i in idx[sel]:
            rc = torch.stack([i // w, i % w])
            if all(int((rc - k).abs().max()) >= md for k in keep):
                keep.append(rc)
                if len(keep) == num_peaks:
                    break
        batch *= 4
    return torch.stack(keep) if keep else empty


def _border(min_distance: int, exclude_border: bool | int) -> int:
    return int(min_distance) if exclude_border is True else int(exclude_border or 0)


def find_peaks(
    q: torch.Tensor,
    *,
    min_distance: int = 20,
    threshold: float = 0.2,
    exclude_border: bool | int = True,
    num_peaks: int = 1,
) -> list[torch.Tensor]:
    """``skimage.feature.peak_local_max`` on each of ``(N, H, W)``: a list of (P, 2) (row, col).

    A peak equals the maximum of its (2·min_distance+1)² window, is strictly above ``threshold``,
    lies at least ``exclude_border`` px (``True``: ``min_distance``) from the border, and is at
    Chebyshev distance >= ``min_distance`` from every higher accepted peak. A constant map has none.
    """
    if q.ndim != 3:
        raise ValueError(f"expected (N, H, W) maps, got shape {tuple(q.shape)}")
    md = int(min_distance)
    border = _border(md, exclude_border)
    _, h, w = q.shape
    out = []
    for qb in q:
        if bool(qb.max() == qb.min()):
            out.append(torch.zeros((0, 2), dtype=torch.long, device=q.device))
            continue
        out.append(_peaks_one(qb, md, threshold, (border, h - border, border, w - border), num_peaks))
    return out


def _hot_region(qb: torch.Tensor, sigma: float, threshold: float) -> tuple[torch.Tensor, int, int] | None:
    """The smoothed map where it can exceed ``threshold``, with its (row, col) offset; ``None`` if nowhere.

    The blur is a weighted mean, so a smoothed value above the threshold needs a raw value above it
    within the kernel radius r: only the bounding box of such pixels grown by r can hold a peak, and
    everything outside it is <= threshold, so it can neither be a peak nor beat one. That box is
    blurred exactly from the box grown by 2r (true image edges replicate, as 'nearest' does). Model
    outputs are low on most of the image, so this is usually a small part of the map.
    """
    h, w = qb.shape
    rows = torch.nonzero(qb.amax(dim=1) > threshold).flatten()
    if len(rows) == 0:
        return None
    cols = torch.nonzero(qb.amax(dim=0) > threshold).flatten()
    # A constant map has no peak (skimage's rule); it can only matter when every row/col is hot.
    if len(rows) == h and len(cols) == w and bool(qb.min() == qb.max()):
        return None
    if sigma <= 0:
        r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        return qb[r0:r1, c0:c1], r0, c0
    r = int(4.0 * sigma + 0.5)
    lo_r, hi_r = int(rows[0]), int(rows[-1]) + 1
    lo_c, hi_c = int(cols[0]), int(cols[-1]) + 1
    ir0, ir1 = max(0, lo_r - r), min(h, hi_r + r)  # where peaks may be
    ic0, ic1 = max(0, lo_c - r), min(w, hi_c + r)
    br0, br1 = max(0, lo_r - 2 * r), min(h, hi_r + 2 * r)  # what their smoothed values depend on
    bc0, bc1 = max(0, lo_c - 2 * r), min(w, hi_c + 2 * r)
    crop = gaussian_blur(qb[None, br0:br1, bc0:bc1], sigma)[0]
    return crop[ir0 - br0 : ir1 - br0, ic0 - bc0 : ic1 - bc0], ir0, ic0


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
) -> list[Grasps]:
    """Ranked grasps from maps of shape ``(..., H, W)`` (tensors or arrays): one ``Grasps`` per map.

    Returns a flat list over the leading dimensions (e.g. ``B * P`` for GraspSAM's ``[B, P, h, w]``),
    each in input pixels (map pixels times ``stride``), best quality first, at most ``top_k``. A map
    without a peak above ``threshold`` gives an empty ``Grasps``.
    """
    if angle_smoothing not in ("vector", "angle"):
        raise ValueError(f"angle_smoothing must be 'vector' or 'angle', got {angle_smoothing!r}")
    if top_k < 1:
        raise ValueError(f"top_k must be >= 1, got {top_k}")
    maps = [_as_maps(m, n) for m, n in zip((quality, angle_cos, angle_sin, width), MAP_NAMES)]
    shape = maps[0].shape
    for m, n in zip(maps, MAP_NAMES):
        if m.shape != shape:
            raise ValueError(f"{n} has shape {tuple(m.shape)}, quality has {tuple(shape)}")
    h, w = shape[-2:]
    q, c, s, wd = (m.reshape(-1, h, w) for m in maps)
    with torch.no_grad():
        md = int(min_distance)
        border = _border(md, exclude_border)
        out = []
        for b in range(q.shape[0]):
            qb = q[b]
            region = _hot_region(qb, sigma_quality, threshold)
            if region is None:
                out.append(Grasps.empty())
                continue
            qs, oy, ox = region
            allowed = (border - oy, h - border - oy, border - ox, w - border - ox)
            rc_local = _peaks_one(qs, md, threshold, allowed, top_k)
            if len(rc_local) == 0:
                out.append(Grasps.empty())
                continue
            peak_q = qs[rc_local[:, 0], rc_local[:, 1]]
            rc = rc_local + torch.tensor([oy, ox], device=rc_local.device)
            rows, cols = rc[:, 0], rc[:, 1]
            if angle_smoothing == "vector":
                cs = _smoothed_at(c[b], rows, cols, sigma_angle)
                sn = _smoothed_at(s[b], rows, cols, sigma_angle)
                ang = 0.5 * torch.atan2(sn, cs)
            else:
                ang = _smoothed_at(0.5 * torch.atan2(s[b], c[b]), rows, cols, sigma_angle)
            wpx = _smoothed_at(wd[b], rows, cols, sigma_width) * width_scale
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


def dihedral_points(xy: torch.Tensor, d: int, size: int) -> torch.Tensor:
    """Points ``(..., 2)`` of a ``size`` x ``size`` image under symmetry ``d`` of
    :func:`graspsam.data.transforms.dihedral_sample` (``d % 4`` quarter turns as ``np.rot90``, then a
    left-right mirror when ``d >= 4``). Pixel-index coordinates, as SAM's prompts and
    :meth:`Grasps.rotated90` use them: (x, y) -> (y, size - 1 - x) per turn, x -> size - 1 - x."""
    k, mirror = int(d) % 4, int(d) >= 4
    x, y = xy[..., 0], xy[..., 1]
    last = size - 1
    for _ in range(k):
        x, y = y, last - x
    if mirror:
        x = last - x
    return torch.stack([x, y], dim=-1)


def apply_dihedral(x: torch.Tensor, d: int) -> torch.Tensor:
    """A square image tensor ``(..., H, W)`` under symmetry ``d``: ``d % 4`` quarter turns (as
    ``np.rot90``), then a left-right mirror when ``d >= 4``; :func:`undo_dihedral_maps` inverts it for
    the maps predicted on the result."""
    x = torch.rot90(x, int(d) % 4, dims=(-2, -1))
    return x.flip(-1) if int(d) >= 4 else x


def undo_dihedral_maps(maps: dict[str, torch.Tensor], d: int) -> dict[str, torch.Tensor]:
    """Maps ``(..., H, W)`` predicted on an image under symmetry ``d``, back in the original frame.

    Scalar maps (quality, width, mask logits) only move. A grasp angle becomes ``σ(θ + ε k π/2)``
    under the symmetry (ε = ±1 by the angle convention, σ = -1 for a mirror), so its double-angle
    channels come back as ``cos 2θ = (-1)^k cos 2θ'`` and ``sin 2θ = σ (-1)^k sin 2θ'``, whatever ε is.
    """
    k, mirror = int(d) % 4, int(d) >= 4
    out = {}
    for name, m in maps.items():
        if mirror:
            m = m.flip(-1)
        m = torch.rot90(m, -k, dims=(-2, -1))
        if name == "angle_cos" and k % 2:
            m = -m
        elif name == "angle_sin" and (k % 2) != mirror:
            m = -m
        out[name] = m
    return out
