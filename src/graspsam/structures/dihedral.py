"""The 8 symmetries of the square (4 quarter turns, each with or without a mirror) on images, points and
grasp maps: test-time augmentation and training augmentation share them.
"""

from __future__ import annotations

import torch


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


DIHEDRAL = 8  # the symmetries of the square: 4 quarter turns, each with or without a mirror
