"""The object zoom's geometry (``GraspPredictor(zoom=k)``): which crop a prompt's second pass sees,
and the prompt in that crop's pixels."""

from __future__ import annotations

import numpy as np

from graspsam.data.prompts import mask_box
from graspsam.data.transforms import object_crop_box
from graspsam.structures.prompts import Prompt


def zoom_box(
    mask: np.ndarray, prompt: Prompt, zoom: float, min_side: int, max_side: float | None = None
) -> tuple[int, int, int, int] | None:
    """The crop (x0, y0, x1, y1) around the first answer's ``mask`` and the prompt's box and
    foreground points (:func:`graspsam.data.transforms.object_crop_box`), or None where the zoom does
    not apply: an empty mask, an object whose mask box's longer side is over ``max_side`` times the
    image's longer side, or a crop that would be the whole image."""
    if not mask.any():
        return None
    h, w = mask.shape
    if max_side is not None:
        x0, y0, x1, y1 = mask_box(mask)  # inclusive pixel indices
        if max(x1 - x0, y1 - y0) + 1 > max_side * max(h, w):
            return None
    corners = None if prompt.box is None else prompt.box.reshape(2, 2)
    clicks = None if prompt.point_coords is None else prompt.point_coords[prompt.point_labels == 1]
    include = [a for a in (corners, clicks) if a is not None and len(a)]
    box = object_crop_box(mask, zoom, min_side, include=np.concatenate(include) if include else None)
    return None if (box[2] - box[0], box[3] - box[1]) == (w, h) else box


def prompt_in_crop(prompt: Prompt, x0: int, y0: int) -> Prompt:
    """``prompt`` in the pixels of a crop whose corner is (x0, y0). Background points outside the crop
    are passed on as they are: SAM's prompt encoder takes coordinates beyond the image edge."""
    return Prompt(
        point_coords=None if prompt.point_coords is None else prompt.point_coords - [x0, y0],
        point_labels=prompt.point_labels,
        box=None if prompt.box is None else prompt.box - [x0, y0, x0, y0],
        meta=prompt.meta,
    )
