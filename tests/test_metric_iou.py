"""Rotated-rectangle IoU with answers worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from graspsam.evaluation.iou import rect_iou_exact, rect_iou_raster
from graspsam.structures.grasps import Grasps
from graspsam.structures.polygons import rasterize_polygon


def _rect(cx, cy, angle_deg, width, jaw):
    return Grasps([[cx, cy]], np.radians(angle_deg), width, jaw, 1).corners


@pytest.mark.parametrize("fn", [rect_iou_exact, rect_iou_raster])
def test_identical_is_one_and_disjoint_is_zero(fn):
    a = _rect(100, 100, 17, 60, 20)
    assert np.isclose(fn(a, a)[0, 0], 1.0)
    assert fn(a, _rect(300, 100, 17, 60, 20))[0, 0] == 0.0


def test_square_rotated_by_30_degrees_about_its_centre():
    # Each edge of the rotated square cuts a corner triangle with legs h(1 - tan 15deg) and
    # h(1 - tan 30deg) off the other: overlap 4h^2 - 4 * legs/2, which gives IoU = sqrt(3) - 1.
    h = 100.0
    leg1, leg2 = h * (1 - np.tan(np.radians(15))), h * (1 - np.tan(np.radians(30)))
    inter = 4 * h * h - 4 * leg1 * leg2 / 2
    expected = inter / (8 * h * h - inter)
    assert np.isclose(expected, np.sqrt(3) - 1)
    a, b = _rect(300, 300, 0, 2 * h, 2 * h), _rect(300, 300, 30, 2 * h, 2 * h)
    assert np.isclose(rect_iou_exact(a, b)[0, 0], expected, atol=1e-9)
    assert abs(rect_iou_raster(a, b)[0, 0] - expected) < 0.01


def test_partial_overlaps_by_hand():
    a = _rect(0 + 50, 50, 0, 10, 4)
    shifted = _rect(55, 50, 0, 10, 4)  # overlap 5 x 4 = 20 of union 60
    assert np.isclose(rect_iou_exact(a, shifted)[0, 0], 1 / 3)
    cross = _rect(50, 50, 90, 10, 4)  # a 4 x 4 square in common: 16 / (40 + 40 - 16)
    assert np.isclose(rect_iou_exact(a, cross)[0, 0], 0.25)
    # Corner overlap of two 10 x 10 squares offset by (5, 5): 25 / 175.
    assert np.isclose(rect_iou_exact(_rect(50, 50, 0, 10, 10), _rect(55, 55, 0, 10, 10))[0, 0], 25 / 175)


def test_pairwise_matrix_and_elementwise_agree():
    g = Grasps([[50, 50], [60, 52], [200, 200]], [0.1, 0.5, 1.0], [40, 30, 20], [10, 12, 8], 1)
    m = rect_iou_exact(g.corners, g.corners)
    assert m.shape == (3, 3) and np.allclose(np.diag(m), 1) and np.allclose(m, m.T)
    np.testing.assert_allclose(
        rect_iou_exact(g.corners, g.corners[::-1], pairwise=False), np.diag(m[:, ::-1])
    )
    # Corner order (clockwise or counter-clockwise) does not matter.
    assert np.isclose(rect_iou_exact(g.corners[:1], g.corners[:1, ::-1])[0, 0], 1.0)


def test_raster_fill_rules_of_skimage_polygon():
    square = np.array([[0, 0], [4, 0], [4, 2], [0, 2]], float)
    # scikit-image >= 0.19 fills pixels on edges and vertices too; older releases were half-open.
    rr, cc = rasterize_polygon(square)
    assert sorted(zip(rr.tolist(), cc.tolist())) == [(r, c) for r in range(3) for c in range(5)]
    rr, cc = rasterize_polygon(square, include_boundary=False)
    assert sorted(zip(rr.tolist(), cc.tolist())) == [(r, c) for r in (0, 1) for c in range(4)]
    # A diamond: (2, 0) (4, 2) (2, 4) (0, 2) holds its 4 vertices, 4 edge midpoints and the centre.
    rr, cc = rasterize_polygon(np.array([[2, 0], [4, 2], [2, 4], [0, 2]], float))
    assert len(rr) == 13 and (2, 2) in set(zip(rr.tolist(), cc.tolist()))


def test_raster_drops_negative_coordinates_as_the_reference_does():
    # A rectangle sticking out of the left edge is truncated to its visible part before the IoU.
    a = np.array([[[-10, 0], [10, 0], [10, 10], [-10, 10]]], float)
    b = np.array([[[0, 0], [10, 0], [10, 10], [0, 10]]], float)
    assert np.isclose(rect_iou_exact(a, b)[0, 0], 0.5)
    assert np.isclose(rect_iou_raster(a, b)[0, 0], 1.0)


def test_small_rectangles_differ_a_little_between_variants():
    gt = _rect(40.3, 30.7, 12, 20, 6)
    pred = _rect(42.1, 31.2, 20, 22, 11)
    e, r = rect_iou_exact(gt, pred)[0, 0], rect_iou_raster(gt, pred)[0, 0]
    assert 0 < e < 1 and abs(e - r) < 0.06


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError, match=r"\(N, 4, 2\)"):
        rect_iou_exact(np.zeros((1, 3, 2)), np.zeros((1, 4, 2)))
    with pytest.raises(ValueError, match="NaN"):
        rect_iou_raster(np.full((1, 4, 2), np.nan), np.zeros((1, 4, 2)))


def test_a_rectangle_larger_than_any_image_costs_no_huge_canvas(monkeypatch):
    """A diverging model's opening of millions of pixels: the IoU is its intersection with the other
    rectangle over its geometric area, as the filled pixels would give to within the perimeter."""
    import tracemalloc

    from graspsam.evaluation import iou as iou_module
    from graspsam.structures.grasps import Grasps

    gt = Grasps([[50.0, 40.0]], 0.3, 30.0, 12.0, 1.0).corners
    wide = Grasps([[60.0, 45.0]], 0.1, 200.0, 90.0, 1.0).corners
    exact = iou_module.rect_iou_raster(wide, gt)
    monkeypatch.setattr(iou_module, "HUGE_PIXELS", 1000)  # the same pair through the huge-rectangle path
    approx = iou_module.rect_iou_raster(wide, gt)
    assert exact[0, 0] > 0 and abs(approx[0, 0] - exact[0, 0]) / exact[0, 0] < 0.05
    assert abs(iou_module.rect_iou_raster(gt, wide)[0, 0] - approx[0, 0]) < 1e-12
    monkeypatch.undo()
    giant = Grasps([[60.0, 45.0]], 0.1, 1.2e7, 6e6, 1.0).corners
    tracemalloc.start()
    value = iou_module.rect_iou_raster(giant, gt)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert 0.0 < value[0, 0] < 1e-9 and peak < 50e6
    np.testing.assert_array_equal(iou_module.rect_iou_raster(giant, giant, pairwise=False), [0.0])
