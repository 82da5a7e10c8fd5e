"""Cross-check against scikit-image, the reference implementation the field's evaluation calls.

scikit-image is only a dev dependency: without it these tests skip.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from graspsam.evaluation.iou import rect_iou_raster
from graspsam.evaluation.metric import grasp_success
from graspsam.structures.grasps import Grasps
from graspsam.structures.map_filters import find_peaks, gaussian_blur
from graspsam.structures.polygons import rasterize_polygon

skimage = pytest.importorskip("skimage", reason="scikit-image (dev extra) is not installed")
from skimage.draw import polygon  # noqa: E402
from skimage.feature import peak_local_max  # noqa: E402
from skimage.filters import gaussian  # noqa: E402


def _reference_iou(p: np.ndarray, q: np.ndarray) -> float:
    """GG-CNN's GraspRectangle.iou body (canvas of the joint extent), on (x, y) corners."""
    rr1, cc1 = polygon(p[:, 1], p[:, 0])
    rr2, cc2 = polygon(q[:, 1], q[:, 0])
    if len(rr1) == 0 or len(rr2) == 0:
        return 0.0
    canvas = np.zeros((max(rr1.max(), rr2.max()) + 1, max(cc1.max(), cc2.max()) + 1))
    canvas[rr1, cc1] += 1
    canvas[rr2, cc2] += 1
    union = np.sum(canvas > 0)
    return float(np.sum(canvas == 2) / union) if union else 0.0


def _random_pairs(n: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        a = Grasps(
            rng.uniform(-10, 110, (1, 2)),
            rng.uniform(-1.6, 1.6, 1),
            rng.uniform(4, 60, 1),
            rng.uniform(2, 30, 1),
            1,
        )
        b = Grasps(
            a.center + rng.normal(0, 6, (1, 2)),
            a.angle + rng.normal(0, 0.5, 1),
            a.width * rng.uniform(0.6, 1.4),
            a.jaw * rng.uniform(0.5, 2),
            1,
        )
        yield a, b


def test_polygon_fill_equals_skimage():
    for a, _ in _random_pairs(150, 0):
        c = a.corners[0]
        rr, cc = polygon(c[:, 1], c[:, 0])
        mine = rasterize_polygon(c)
        assert sorted(zip(rr.tolist(), cc.tolist())) == sorted(zip(*(m.tolist() for m in mine)))


def test_raster_iou_and_success_equal_the_reference_rule():
    for a, b in _random_pairs(150, 1):
        ref = _reference_iou(a.corners[0], b.corners[0])
        assert np.isclose(rect_iou_raster(a.corners, b.corners)[0, 0], ref)
        gate = abs((a.angle[0] - b.angle[0] + np.pi / 2) % np.pi - np.pi / 2) <= np.pi / 6
        assert grasp_success(a, b)[0] == (gate and ref > 0.25)


def test_peaks_and_blur_equal_skimage():
    rng = np.random.default_rng(2)
    for _ in range(20):
        img = gaussian(rng.random((80, 100)), sigma=rng.uniform(1, 4), preserve_range=True).astype(np.float32)
        img = (img - img.min()) / (img.max() - img.min())
        k, md, thr = int(rng.integers(1, 8)), int(rng.integers(2, 25)), float(rng.uniform(0, 0.8))
        ref = peak_local_max(img, min_distance=md, threshold_abs=thr, num_peaks=k)
        got = find_peaks(torch.from_numpy(img)[None], min_distance=md, threshold=thr, num_peaks=k)[0]
        assert got.tolist() == ref.tolist()
    x = rng.random((1, 60, 90)).astype(np.float32)
    ref = gaussian(x[0].astype(np.float64), 2.0, preserve_range=True)
    np.testing.assert_allclose(gaussian_blur(torch.from_numpy(x), 2.0)[0].numpy(), ref, atol=1e-5)
