"""Converters between ``Grasps`` and the Jacquard / Grasp-Anything / Cornell encodings."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from graspsam.structures.grasps import Grasps


def test_jacquard_theta_is_clockwise_on_screen_so_it_is_negated():
    # Jacquard theta = 90 deg in image axes (y down): the jaws close along +y (downwards).
    g = Grasps.from_jacquard([[100.0, 50.0, 90.0, 40.0, 10.0]])
    np.testing.assert_allclose(g.axis[0], [0.0, 1.0], atol=1e-12)
    c = g.corners[0]
    np.testing.assert_allclose(np.linalg.norm(c[1] - c[0]), 40.0)
    np.testing.assert_allclose(np.linalg.norm(c[2] - c[1]), 10.0)
    # 30 deg y-down is -30 deg counter-clockwise.
    assert np.isclose(Grasps.from_jacquard([[0, 0, 30, 5, 1]]).angle[0], -np.pi / 6)


def test_jacquard_round_trip_and_text_is_crlf():
    rows = np.array([[470.14815, 253.89551, 68.2615, 25.5, 25.6211], [1.0, 2.0, -6.7135, 27.0, 27.129]])
    g = Grasps.from_jacquard(rows)
    np.testing.assert_allclose(g.to_jacquard(), rows, atol=1e-9)
    text = g.to_jacquard_text()
    assert text.count("\r\n") == 2
    assert text.splitlines()[0] == "470.14815;253.89551;68.2615;25.5;25.6211"


def test_grasp_anything_rows_accept_tensors_and_round_trip():
    rows = torch.tensor([[0.012, 200.0, 150.0, 60.0, 20.0, 155.9], [0.011, 10.0, 20.0, 30.0, 8.0, 26.8]])
    g = Grasps.from_grasp_anything(rows)
    assert g.quality.tolist() == [1.0, 1.0]  # the file's tiny score is not a probability
    assert np.isclose(np.degrees(g.angle[1]), -26.8)
    back = Grasps.from_grasp_anything(g.to_grasp_anything(), keep_quality=True)
    np.testing.assert_allclose(back.center, g.center, atol=1e-4)
    np.testing.assert_allclose(back.angle, g.angle, atol=1e-5)
    assert g.to_grasp_anything()[:, 5].min() >= 0 and g.to_grasp_anything()[:, 5].max() < 180
    kept = Grasps.from_grasp_anything(rows, keep_quality=True)
    np.testing.assert_allclose(kept.quality, [0.012, 0.011], atol=1e-7)


def test_cornell_corners_round_trip_through_text():
    corners = np.array([[[310, 269.716], [313, 301], [341, 298], [338, 266.716]]])
    g = Grasps.from_cornell(corners)
    # p0 -> p1 is the grasp axis: 3 px right, 31.284 px down.
    assert np.isclose(g.width[0], np.hypot(3, 31.284))
    assert np.isclose(g.jaw[0], np.hypot(28, 3))
    assert np.isclose(g.angle[0], np.arctan2(-31.284, 3))
    lines = g.to_cornell_text().split("\r\n")
    assert len([ln for ln in lines if ln]) == 4
    again = Grasps.from_cornell(
        np.array([[float(v) for v in ln.split()] for ln in lines if ln]).reshape(1, 4, 2)
    )
    np.testing.assert_allclose(again.center, g.center, atol=1e-3)
    np.testing.assert_allclose(again.width, g.width, atol=1e-3)


@pytest.mark.parametrize("rows", [[[1, 2, 3]], [[1, 2, 3, np.nan, 5]]])
def test_bad_rows_are_rejected_with_the_format_named(rows):
    with pytest.raises(ValueError, match="Jacquard"):
        Grasps.from_jacquard(rows)


def test_empty_rows_give_empty_grasps():
    assert len(Grasps.from_jacquard(np.zeros((0, 5)))) == 0
    assert len(Grasps.from_grasp_anything(torch.zeros(0, 6))) == 0


def test_xywhr_is_ultralytics_obb_of_the_same_rectangles():
    g = Grasps(center=[[40.0, 30.0], [10.0, 70.0], [5.0, 5.0]], angle=[0.3, -1.2, np.pi / 2 - 1e-3],
               width=[50.0, 20.0, 8.0], jaw=[12.0, 9.0, 4.0], quality=[0.9, 0.5, 0.1])
    xywhr = g.xywhr
    assert xywhr.shape == (3, 5) and ((xywhr[:, 4] >= 0) & (xywhr[:, 4] < np.pi)).all()
    # Ultralytics' definition of an oriented box's corners: the w side along (cos r, sin r) in image
    # axes, the h side along (-sin r, cos r).
    cx, cy, w, h, r = xywhr.T
    along = np.stack([np.cos(r), np.sin(r)], axis=1) * (w / 2)[:, None]
    across = np.stack([-np.sin(r), np.cos(r)], axis=1) * (h / 2)[:, None]
    ctr = np.stack([cx, cy], axis=1)
    theirs = np.stack(
        [ctr + along + across, ctr + along - across, ctr - along - across, ctr - along + across], axis=1
    )
    for mine, other in zip(g.corners, theirs):
        # the same four points, in whatever order each writes them
        assert np.abs(mine[:, None] - other[None]).sum(-1).min(axis=1).max() < 1e-9
    back = Grasps.from_xywhr(xywhr, quality=g.quality)
    np.testing.assert_allclose(back.corners, g.corners, atol=1e-9)
    np.testing.assert_allclose(back.quality, g.quality)
    with pytest.raises(ValueError, match="xywhr rows"):
        Grasps.from_xywhr(np.zeros((2, 4)))
