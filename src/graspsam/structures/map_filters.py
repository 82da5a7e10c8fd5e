"""Separable image filters on grasp maps, in torch, exact to scipy.ndimage's: Gaussian blur with edge
padding, maximum filter, and peak finding as skimage.feature.peak_local_max does it.
"""

from __future__ import annotations

import torch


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

    Each pass is one matmul of overlapping 32-px blocks (one gathered copy along x, a strided view
    along y) with a small Toeplitz matrix of the kernel: on CPU this is several times faster than a
    single-channel ``conv2d``, and exact.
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
    # The overlapping blocks are gathered into one contiguous operand first: a 4-D strided operand
    # sends matmul to one small copy per row (10-50x slower at 256-1024 px).
    blocks = p.as_strided((n, h, nbw, b + 2 * r), (h * w2, w2, b, 1)).reshape(-1, b + 2 * r)
    y = (blocks @ t).reshape(n, h, nbw * b)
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



def smoothed_at(
    x: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, sigma: float, step: int = 1
) -> torch.Tensor:
    """Values of ``gaussian_blur(x[None], sigma)`` at (rows, cols) of the (H, W) map ``x`` only.

    ``step > 1``: ``x`` stands for its nearest-neighbour upsampling by ``step`` (each pixel repeated
    ``step`` x ``step`` times, ``repeat_interleave``); rows and cols index that upsampled map, which
    is never built."""
    h, w = x.shape[0] * step, x.shape[1] * step
    if sigma <= 0:
        return x[rows // step, cols // step]
    k = _gaussian_kernel(sigma, x.device, x.dtype)
    r = (len(k) - 1) // 2
    off = torch.arange(-r, r + 1, device=x.device)
    rr = (rows[:, None] + off[None]).clamp(0, h - 1) // step  # P, K
    cc = (cols[:, None] + off[None]).clamp(0, w - 1) // step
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



def peaks_of_one_map(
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



def border_width(min_distance: int, exclude_border: bool | int) -> int:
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
    border = border_width(md, exclude_border)
    _, h, w = q.shape
    out = []
    for qb in q:
        if bool(qb.max() == qb.min()):
            out.append(torch.zeros((0, 2), dtype=torch.long, device=q.device))
            continue
        out.append(peaks_of_one_map(qb, md, threshold, (border, h - border, border, w - border), num_peaks))
    return out



def hot_region(qb: torch.Tensor, sigma: float, threshold: float) -> tuple[torch.Tensor, int, int] | None:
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
