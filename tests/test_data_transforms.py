"""Resize/crop with grasps and masks moved together, model tensors, and the seeded prompt sampler."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from graspsam.data.prompts import PromptSampler
from graspsam.data.transforms import (
    GraspSampleTransform,
    center_crop_box,
    collate_grasp_batch,
    resize_sample,
)
from graspsam.structures.grasps import Grasps
from graspsam.structures.prompts import PromptError


def make_sample(h=60, w=80, depth=True):
    mask = np.zeros((h, w), bool)
    mask[20:40, 30:60] = True
    image = np.zeros((h, w, 3), np.uint8)
    image[mask] = 255
    d = np.full((h, w), 0.9, np.float32)
    d[0, 0] = np.nan
    return {
        "image": image,
        "mask": mask,
        "depth": d if depth else None,
        "grasps": Grasps([[45, 30], [79, 59]], [0.4, 0.0], [20, 10], [6, 4], 1),
        "key": "k",
        "id": "k",
        "split": "base",
        "text": None,
        "meta": {},
    }


def test_stretch_resize_keeps_grasps_on_the_mask():
    s, geom = resize_sample(make_sample(), 128, "stretch")
    assert s["image"].shape == (128, 128, 3) and s["mask"].shape == (128, 128)
    cx, cy = s["grasps"].center[0]
    assert s["mask"][int(cy), int(cx)] and np.isclose(cx, 45 * 128 / 80) and np.isclose(cy, 30 * 128 / 60)
    back = geom.grasps_to_original(s["grasps"])
    np.testing.assert_allclose(back.center, make_sample()["grasps"].center, atol=1e-9)
    np.testing.assert_allclose(back.width, [20, 10], atol=1e-9)
    assert np.isnan(s["depth"]).sum() > 0 and np.nanmax(s["depth"]) == np.float32(0.9)


def test_longest_side_resize_pads_bottom_right():
    s, geom = resize_sample(make_sample(), 160, "longest")
    assert geom.scale == (2.0, 2.0) and geom.valid_size == (120, 160)
    assert s["image"][120:].max() == 0 and not s["mask"][120:].any() and np.isnan(s["depth"][120:]).all()
    np.testing.assert_allclose(s["grasps"].width, [40, 20])


def test_centre_crop_drops_and_counts_grasps_outside():
    sample = make_sample()
    box = center_crop_box(60, 80)
    assert box == (10, 0, 70, 60)
    s, geom = resize_sample(sample, 60, "stretch", crop=box)
    assert len(s["grasps"]) == 1 and s["meta"]["cropped_out"] == 1
    np.testing.assert_allclose(s["grasps"].center[0], [35, 30])
    np.testing.assert_allclose(geom.grasps_to_original(s["grasps"]).center[0], [45, 30])


def test_transform_builds_model_tensors_rgb_and_rgbd():
    t = GraspSampleTransform(64, prompt=PromptSampler("3point", seed=1), use_depth=True)
    out = t(make_sample(), 0)
    assert out["image"].shape == (3, 64, 64) and out["depth"].shape == (1, 64, 64)
    assert out["quality"].shape == (16, 16) and out["mask_lowres"].shape == (16, 16)
    assert out["quality"].max() == 1 and out["point_coords"].shape == (3, 2)
    # The quality target sits on the grasp (input pixels / 4).
    cx, cy = out["grasps"].center[0] / 4
    assert out["quality"][int(cy), int(cx)] == 1
    expected = float(out["grasps"].width[0]) / 32  # width_scale defaults to S/2
    assert torch.isclose(out["width"].max(), torch.tensor(expected, dtype=torch.float32))
    with pytest.raises(ValueError, match="no depth"):
        t(make_sample(depth=False), 0)
    batch = collate_grasp_batch([t(make_sample(), i) for i in range(2)])
    assert batch["image"].shape == (2, 3, 64, 64) and len(batch["grasps"]) == 2
    box_t = GraspSampleTransform(64, prompt=PromptSampler("box"))
    with pytest.raises(ValueError, match="one prompt mode per batch"):
        collate_grasp_batch([t(make_sample(), 0), box_t(make_sample(), 0)])


def test_prompt_sampler_is_deterministic_per_seed_and_index():
    mask = np.zeros((50, 50), bool)
    mask[10:30, 5:45] = True
    s = PromptSampler("10points", seed=3)
    a, b = s(mask, 7), s(mask, 7)
    np.testing.assert_array_equal(a.point_coords, b.point_coords)
    assert not np.array_equal(s(mask, 8).point_coords, a.point_coords)
    assert not np.array_equal(PromptSampler("10points", seed=4)(mask, 7).point_coords, a.point_coords)
    xs, ys = a.point_coords.T.astype(int)
    assert mask[ys, xs].all() and len({(x, y) for x, y in zip(xs, ys)}) == 10  # without replacement
    box = PromptSampler("box")(mask, 0).box
    assert box.tolist() == [5, 10, 44, 29]
    mixed = PromptSampler("mixed", mixed_points=2)(mask, 0)
    assert mixed.kind == "mixed" and len(mixed.point_coords) == 2


def test_small_and_empty_masks():
    mask = np.zeros((20, 20), bool)
    mask[3, 4] = mask[5, 6] = True
    with pytest.warns(UserWarning, match="with replacement"):
        p = PromptSampler("5point", seed=0)(mask, 0)
    assert len(p.point_coords) == 5 and p.meta["with_replacement"]
    with pytest.raises(PromptError, match="empty"):
        PromptSampler("1point")(np.zeros((20, 20), bool), 3)
    with pytest.raises(ValueError, match="unknown prompt kind"):
        PromptSampler("7point")
