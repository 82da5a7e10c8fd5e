"""The success rule (IoU > 0.25 within 30 deg of any GT), top-k, wrong object, Base/New/H."""

from __future__ import annotations

import numpy as np
import pytest

from graspsam.evaluation.metric import (
    GraspSuccessMetric,
    angle_difference,
    evaluate_sample,
    grasp_success,
    harmonic_mean,
)
from graspsam.structures.grasps import Grasps


def G(cx, cy, deg, width, jaw, q=1.0):
    return Grasps([[cx, cy]], np.radians(deg), width, jaw, q)


def test_angle_difference_is_modulo_pi():
    assert np.isclose(np.degrees(angle_difference(np.radians(89), np.radians(-89))), 2)
    assert np.isclose(np.degrees(angle_difference(np.radians(10), np.radians(100))), 90)
    assert np.isclose(np.degrees(angle_difference(np.radians(170), np.radians(0))), 10)


@pytest.mark.parametrize("iou", ["raster", "raster_halfopen", "exact"])
def test_the_30_degree_gate_is_inclusive(iou):
    gt = G(200, 200, 0, 100, 40)
    assert grasp_success(G(200, 200, 30, 100, 40), gt, iou=iou)[0]
    assert not grasp_success(G(200, 200, 31, 100, 40), gt, iou=iou)[0]
    # +89 deg and -89 deg are the same grasp (the bug GG-CNN PR #15 fixed).
    assert grasp_success(G(200, 200, 89, 100, 40), G(200, 200, -89, 100, 40), iou=iou)[0]


def test_jacquard_shaped_grasp_with_consistent_and_inflated_width():
    # peers.md section 6: a centred, aligned prediction with jaw = opening / 2 against a 131.1 x 26.3
    # GT has IoU 26.3 / 65.55 = 0.401; with the opening inflated by 150/112 it drops to 0.224.
    gt = G(512, 512, 20, 131.1, 26.3)
    ok = G(512, 512, 20, 131.1, 131.1 / 2)
    big = 131.1 * 150 / 112
    bad = G(512, 512, 20, big, big / 2)
    r_ok = evaluate_sample(ok, gt, iou="exact")
    r_bad = evaluate_sample(bad, gt, iou="exact")
    assert np.isclose(r_ok.best_iou, 26.3 / 65.55, atol=1e-6) and r_ok.success[1]
    assert np.isclose(r_bad.best_iou, 131.1 * 26.3 / (big * big / 2), atol=1e-6) and not r_bad.success[1]


def test_success_against_any_gt_and_strict_threshold():
    gts = Grasps.concatenate([G(100, 100, 0, 40, 10), G(300, 300, 45, 40, 10)])
    assert grasp_success(G(300, 300, 45, 40, 10), gts)[0]
    # Exactly 0.25 is not a success (the rule is IoU > 0.25).
    a, b = G(50, 50, 0, 10, 4), G(56, 50, 0, 10, 4)  # overlap 4 x 4 = 16, union 64 -> 0.25
    assert not grasp_success(b, a, iou="exact")[0]
    assert grasp_success(G(55.9, 50, 0, 10, 4), a, iou="exact")[0]


def test_top_k_and_no_prediction():
    gt = G(100, 100, 0, 40, 10)
    pred = Grasps.concatenate([G(300, 300, 0, 40, 10, 0.9), G(100, 100, 0, 40, 10, 0.8)])
    r = evaluate_sample(pred, gt, top_k=(1, 2))
    assert r.success == {1: False, 2: True}
    r = evaluate_sample(Grasps.empty(), gt, top_k=(1, 5))
    assert r.success == {1: False, 5: False} and r.n_pred == 0


def test_wrong_object_mask_fails_even_a_matching_grasp():
    gt = G(100, 100, 0, 40, 10)
    target = np.zeros((200, 200), bool)
    target[80:120, 60:140] = True
    other = np.zeros_like(target)
    other[0:40, 0:40] = True
    assert evaluate_sample(gt, gt, pred_mask=target, gt_mask=target, mask_iou_threshold=0.5).success[1]
    r = evaluate_sample(gt, gt, pred_mask=other, gt_mask=target, mask_iou_threshold=0.5)
    assert r.wrong_object and not r.success[1] and r.mask_iou == 0.0
    # The papers' metric (the default) reports the wrong mask but scores the rectangles alone.
    r = evaluate_sample(gt, gt, pred_mask=other, gt_mask=target)
    assert r.wrong_object and r.success[1]


def test_accumulator_base_new_and_h():
    m = GraspSuccessMetric(top_k=(1, 3))
    gt = G(100, 100, 0, 40, 10)
    miss = G(400, 400, 0, 40, 10)
    for pred in (gt, gt, gt, miss):
        m.update(pred, gt, "base")
    for pred in (gt, miss):
        m.update(pred, gt, "new")
    out = m.compute()
    assert out["base"]["success_rate@1"] == 75.0 and out["new"]["success_rate@1"] == 50.0
    assert np.isclose(out["H"]["H@1"], 2 * 75 * 50 / 125)
    assert out["base"]["samples"] == 4 and out["settings"]["iou"] == "raster"
    m.reset()
    assert "base" not in m.compute()
    with pytest.raises(ValueError, match="ground-truth"):
        m.update(gt, Grasps.empty(), "base")
    with pytest.raises(ValueError, match="iou"):
        GraspSuccessMetric(iou="shapely")


def test_harmonic_mean_edges():
    assert harmonic_mean(0, 80) == 0 and harmonic_mean(80, 80) == 80
