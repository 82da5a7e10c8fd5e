"""Cut an object mask along depth discontinuities, keeping the parts the prompt points at.

A promptable segmenter in clutter often lets a mask run onto a touching or stacked neighbour: the colours
differ little, and the boundary between the two objects is where it hesitates. Depth does not hesitate
there: where one object rests on or leans against another, the surface jumps by centimetres between
adjacent pixels. :func:`cut_mask_at_depth_steps` removes the mask pixels beside such jumps, splits what
is left into connected parts, keeps the parts the prompt selects and gives them back their own rim (the
jump pixels on their side, bar convex corner pixels, which touch the part only diagonally):

* clicks (positive labels): every part holding a click;
* a box, a text prompt or no prompt: the largest part (a box's mask rarely leaves the box, but the
  neighbour it runs onto is usually the smaller piece).

A mask with no step inside it is returned unchanged, so a single object on a table is not touched.
``step`` is in the depth's own unit, metres for :func:`graspsam.inference.poses.depth_to_metres` depth.
Its default (1 cm between adjacent pixels) sits above what a surface tilted by up to about 75 degrees
gives at 2 mm per pixel and below the height of the thinnest objects the simulator drops. It was
chosen on rendered depth; a real sensor's noise grows with distance, and where it reaches the step
between neighbouring pixels, flat surfaces break into parts (the clicked ones are kept): raise
``step`` for such a camera. Pixels with no reading (NaN) always separate parts.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import ndimage

from graspsam.structures.prompts import Prompt

DEFAULT_DEPTH_STEP = 0.01


def depth_steps(depth: np.ndarray, step: float) -> np.ndarray:
    """Pixels on either side of a jump of more than ``step`` to a 4-neighbour; NaN (no reading) counts
    as a jump, so a hole in the depth never joins two parts."""
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be an (H, W) array, got shape {depth.shape}")
    with np.errstate(invalid="ignore"):
        across = ~(np.abs(np.diff(depth, axis=1)) <= step)
        down = ~(np.abs(np.diff(depth, axis=0)) <= step)
    out = np.zeros(depth.shape, dtype=bool)
    out[:, 1:] |= across
    out[:, :-1] |= across
    out[1:, :] |= down
    out[:-1, :] |= down
    return out


def cut_mask_at_depth_steps(mask: np.ndarray, depth: np.ndarray,
                            prompt: Prompt | dict[str, Any] | None = None,
                            step: float = DEFAULT_DEPTH_STEP) -> np.ndarray:
    """``mask`` without the parts that a depth step separates from what ``prompt`` points at (see the
    module docstring); a boolean array of the mask's shape. An empty mask or one that no step splits
    comes back as it was; clicks that all miss the parts (on step pixels, say) select the largest."""
    mask = np.asarray(mask, dtype=bool)
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[..., 0]
    if mask.shape != depth.shape:
        raise ValueError(f"mask shape {mask.shape} does not match the depth {depth.shape}")
    if not (np.isfinite(step) and step > 0):
        raise ValueError(f"step must be positive, got {step}")
    steps = depth_steps(depth, step) & mask
    if not steps.any():
        return mask.copy()
    parts, n = ndimage.label(mask & ~steps)
    if n <= 1:
        return mask.copy()
    keep = _selected_parts(parts, n, _as_prompt(prompt))
    if not keep:
        return mask.copy()
    kept = np.isin(parts, keep)
    # A jump marks the pixels on both of its sides: give back only those on the kept parts' side.
    return kept | (ndimage.binary_dilation(kept) & steps)


def _as_prompt(prompt: Prompt | dict[str, Any] | None) -> Prompt | None:
    if prompt is None or isinstance(prompt, Prompt):
        return prompt
    return Prompt(**prompt)


def _selected_parts(parts: np.ndarray, n: int, prompt: Prompt | None) -> list[int]:
    if prompt is not None and prompt.point_coords is not None:
        h, w = parts.shape
        picked = set()
        for (x, y), label in zip(prompt.point_coords, prompt.point_labels):
            col, row = int(np.floor(x)), int(np.floor(y))
            if label == 1 and 0 <= col < w and 0 <= row < h and parts[row, col]:
                picked.add(int(parts[row, col]))
        if picked:
            return sorted(picked)
        # Only clicks on step pixels (or negative ones): fall back to the size rule below.
    sizes = ndimage.sum(np.ones(parts.shape), parts, index=np.arange(1, n + 1))
    return [int(np.argmax(sizes)) + 1]
