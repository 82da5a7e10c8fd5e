"""Cutting a mask at depth steps: which parts the prompt keeps, what is left alone, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from graspsam.inference.depth_cut import cut_mask_at_depth_steps, depth_steps
from graspsam.structures.prompts import Prompt


def _two_boxes() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Table at 0.6 m; box A (rows 20-39, cols 10-29) 3 cm tall, touching box B (cols 30-39) 6 cm tall.
    The mask covers both, as a segmenter that ran onto the neighbour would give."""
    depth = np.full((64, 64), 0.6, dtype=np.float32)
    a = np.zeros((64, 64), dtype=bool)
    a[20:40, 10:30] = True
    b = np.zeros((64, 64), dtype=bool)
    b[20:40, 30:40] = True
    depth[a] = 0.57
    depth[b] = 0.54
    return depth, a, b, a | b


def _cornerless(box: np.ndarray) -> np.ndarray:
    """A rectangle's mask without its four corner pixels: rim pixels that touch the kept interior only
    diagonally are not given back."""
    out = box.copy()
    rows, cols = np.nonzero(box)
    for r in (rows.min(), rows.max()):
        for c in (cols.min(), cols.max()):
            out[r, c] = False
    return out


def test_clicks_keep_their_part_with_its_rim():
    depth, a, b, both = _two_boxes()
    on_a = cut_mask_at_depth_steps(both, depth, Prompt(point_coords=[[15.5, 30.5], [20.5, 25.5]]))
    # A's rim pixels, beside the step to B and to the table, come back; B's beside the step do not.
    assert np.array_equal(on_a, _cornerless(a))
    on_b = cut_mask_at_depth_steps(both, depth, {"point_coords": [[35.0, 30.0]]})
    assert np.array_equal(on_b, _cornerless(b))
    both_clicked = cut_mask_at_depth_steps(both, depth, Prompt(point_coords=[[15, 30], [35, 30]]))
    assert np.array_equal(both_clicked, _cornerless(a) | _cornerless(b))


def test_a_box_a_text_prompt_or_none_keep_the_largest_part():
    depth, a, _, both = _two_boxes()
    for prompt in (Prompt(box=[8, 18, 42, 42]), Prompt(text="the box"), None):
        assert np.array_equal(cut_mask_at_depth_steps(both, depth, prompt), _cornerless(a))
    # Clicks that select no part (off the image, or only background clicks) fall back to the same.
    odd = Prompt(point_coords=[[35.0, 30.0], [200.0, 5.0]], point_labels=[0, 1])
    assert np.array_equal(cut_mask_at_depth_steps(both, depth, odd), _cornerless(a))


def test_masks_no_step_splits_are_left_alone():
    depth, a, _, both = _two_boxes()
    # One object on the table: the only steps are on its border, which do not split it.
    assert np.array_equal(cut_mask_at_depth_steps(a, depth, Prompt(point_coords=[[15, 30]])), a)
    flat = np.full(depth.shape, 0.6, dtype=np.float32)
    assert np.array_equal(cut_mask_at_depth_steps(both, flat, None), both)
    empty = np.zeros_like(both)
    assert not cut_mask_at_depth_steps(empty, depth, None).any()
    # A step smaller than ``step`` is not a cut: A and B differ by 3 cm (B stands 6 cm off the table).
    assert np.array_equal(cut_mask_at_depth_steps(both, depth, Prompt(point_coords=[[15, 30]]), step=0.035),
                          both)


def test_missing_depth_separates_parts():
    depth = np.full((32, 32), 0.6, dtype=np.float32)
    mask = np.zeros((32, 32), dtype=bool)
    mask[8:24, 4:28] = True
    depth[mask] = 0.55
    depth[8:24, 15:17] = np.nan  # a column with no reading runs through the mask
    assert depth_steps(depth, 0.01)[8:24, 14:18].all()
    left = cut_mask_at_depth_steps(mask, depth[..., None], Prompt(point_coords=[[6.0, 16.0]]))
    assert left[9:23, 4:15].all() and left[8:24, 5:14].all() and not left[:, 15:].any()


def test_bad_input_is_refused():
    depth, _, _, both = _two_boxes()
    with pytest.raises(ValueError, match="does not match the depth"):
        cut_mask_at_depth_steps(both[:10], depth)
    with pytest.raises(ValueError, match="step must be positive"):
        cut_mask_at_depth_steps(both, depth, step=0.0)
    with pytest.raises(ValueError, match="depth must be an"):
        depth_steps(np.zeros((4, 4, 3)), 0.01)


def test_exported_from_the_inference_package():
    import graspsam.inference as inference
    from graspsam.inference.reranker import GraspReranker

    assert inference.cut_mask_at_depth_steps is cut_mask_at_depth_steps
    assert inference.GraspReranker is GraspReranker
    assert {"GraspReranker", "cut_mask_at_depth_steps"} <= set(inference.__all__)
