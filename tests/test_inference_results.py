"""GraspResult: JSON round trip, RLE masks, plotting, saving, poses."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from graspsam.inference.predictor import GraspPredictor
from graspsam.inference.results import GraspResult, draw_grasps, mask_to_rle, rle_to_mask
from graspsam.structures.grasps import Grasps
from inference_standin import StandInGraspSAM


def _result() -> GraspResult:
    img = np.random.default_rng(0).integers(0, 256, (100, 200, 3), dtype=np.uint8)
    pred = GraspPredictor(StandInGraspSAM())
    pred.set_image(img)
    return pred.predict(point_coords=[[120, 40], [10, 10]], point_labels=[1, 0], top_k=3)


def test_rle_round_trip() -> None:
    rng = np.random.default_rng(1)
    for shape in [(1, 1), (7, 5), (40, 33)]:
        for fill in (0.0, 0.3, 1.0):
            m = rng.random(shape) < fill
            rle = mask_to_rle(m)
            assert sum(rle["counts"]) == m.size
            assert np.array_equal(rle_to_mask(rle), m)
    with pytest.raises(ValueError, match="counts sum"):
        rle_to_mask({"size": [2, 2], "counts": [1, 1]})


def test_json_round_trip() -> None:
    res = _result()
    assert len(res.grasps) >= 1 and res.mask.any()
    text = res.to_json(include_maps=True)
    back = GraspResult.from_json(text)
    assert np.array_equal(back.mask, res.mask)
    np.testing.assert_allclose(back.grasps.center, res.grasps.center)
    np.testing.assert_allclose(back.grasps.angle, res.grasps.angle)
    np.testing.assert_allclose(back.grasps.width, res.grasps.width)
    np.testing.assert_allclose(back.grasps.quality, res.grasps.quality)
    for k in ("quality", "angle", "width"):
        np.testing.assert_allclose(back.maps[k], res.maps[k], rtol=1e-6)
    assert back.maps_scale == pytest.approx(res.maps_scale)
    np.testing.assert_allclose(back.prompt.point_coords, res.prompt.point_coords)
    np.testing.assert_array_equal(back.prompt.point_labels, res.prompt.point_labels)
    assert back.timings == pytest.approx(res.timings)
    # And the dict is plain JSON (no numpy scalars sneaking through).
    data = json.loads(res.to_json())
    assert set(data) >= {"image_size", "prompt", "grasps", "mask", "timings_ms", "mask_score"}
    g = data["grasps"][0]
    assert set(g) >= {"center", "angle", "angle_deg", "width", "jaw", "quality", "corners"}
    assert "maps" not in data  # large: only on request


def test_plot_draws_mask_and_grasps() -> None:
    res = _result()
    img = res.image
    out = res.plot()
    assert out.shape == img.shape and out.dtype == np.uint8
    changed = np.any(out != img, axis=2)
    assert changed[res.mask].mean() > 0.9  # the mask is tinted
    x, y = res.grasps.center[0].round().astype(int)
    assert changed[y, x]  # the best grasp's centre dot
    blank = GraspResult(grasps=Grasps.empty(), mask=np.zeros((100, 200), bool), image_size=(100, 200))
    assert np.array_equal(blank.plot(img, show_prompt=False), img)  # nothing to draw: unchanged
    with pytest.raises(ValueError, match="needs the image"):
        blank.plot()
    with pytest.raises(ValueError, match="does not match"):
        res.plot(np.zeros((5, 5, 3), np.uint8))
    with pytest.raises(ValueError, match="HWC uint8"):
        draw_grasps(np.zeros((5, 5)), Grasps.empty())


def test_save_png_and_json(tmp_path) -> None:
    res = _result()
    png = res.save(tmp_path / "out" / "overlay.png")
    assert np.array_equal(np.asarray(Image.open(png)), res.plot())
    js = res.save(tmp_path / "out" / "result.json")
    assert np.array_equal(GraspResult.from_json(js.read_text()).mask, res.mask)


def test_map_at_image_size_and_poses() -> None:
    res = _result()
    q = res.map_at_image_size("quality")
    assert q.shape == (100, 200)
    x, y = res.grasps.center[0].round().astype(int)
    assert q[y, x] >= 0.5 * q.max()  # the peak lands where the grasp is
    with pytest.raises(KeyError):
        res.map_at_image_size("depth")
    depth = np.full((100, 200), 0.6, np.float32)
    poses = res.to_poses(depth, [300, 300, 100, 50])
    assert len(poses) == len(res.grasps) and poses[0].valid
    assert poses[0].position[2] == pytest.approx(0.6)
    with pytest.raises(ValueError, match="does not match the image"):
        res.to_poses(np.ones((5, 5)), [300, 300, 100, 50])
    with pytest.raises(ValueError, match="no depth"):
        res.to_poses(None, [300, 300, 100, 50])
    # Depth given to set_image is kept with the result.
    pred = GraspPredictor(StandInGraspSAM())
    pred.set_image(res.image, depth=np.full((100, 200), 900, np.uint16))
    (pose, *_) = pred.predict(point_coords=[[120, 40]]).to_poses(None, [300, 300, 100, 50], depth_scale=0.001)
    assert pose.position[2] == pytest.approx(0.9)


def test_to_supervision_detections() -> None:
    sv = pytest.importorskip("supervision")
    mask = np.zeros((100, 200), bool)
    mask[20:60, 90:150] = True
    grasps = Grasps(center=[[120, 40], [100, 30], [140, 55]], angle=[0.4, -1.0, 1.5], width=[37.5, 20, 30],
                    jaw=[18.75, 10, 15], quality=[0.9, 0.7, 0.4])
    res = GraspResult(grasps=grasps, mask=mask, image_size=(100, 200))
    det = res.to_supervision()
    assert isinstance(det, sv.Detections) and len(det) == len(res.grasps) == 3
    corners = det.data["xyxyxyxy"]
    np.testing.assert_allclose(corners, res.grasps.corners, rtol=1e-6)
    np.testing.assert_allclose(det.xyxy[:, :2], corners.min(axis=1))
    np.testing.assert_allclose(det.xyxy[:, 2:], corners.max(axis=1))
    np.testing.assert_allclose(det.confidence, res.grasps.quality, rtol=1e-6)
    np.testing.assert_allclose(det.data["width"], res.grasps.width)
    assert det.mask.shape == (3, 100, 200) and (det.mask == res.mask[None]).all()
    assert res.to_supervision(include_mask=False).mask is None
    assert (det.class_id == 0).all() and list(det.data["class_name"]) == ["grasp"] * 3
    # supervision's own oriented-box annotator draws them where the corners are.
    blank = np.zeros((100, 200, 3), np.uint8)
    drawn = sv.OrientedBoxAnnotator(thickness=1).annotate(blank.copy(), det[:1])
    x, y = np.round(corners[0].mean(axis=0)).astype(int)  # the rectangle's centre stays unpainted
    painted = np.argwhere(drawn.any(axis=2))
    assert len(painted) and not drawn[y, x].any()
    assert np.abs(painted[:, ::-1].mean(axis=0) - corners[0].mean(axis=0)).max() < 3
    empty = GraspResult(grasps=Grasps.empty(), mask=np.zeros((100, 200), bool), image_size=(100, 200))
    assert len(empty.to_supervision()) == 0


def test_to_supervision_names_the_missing_package(monkeypatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "supervision", None)
    with pytest.raises(ImportError, match="pip install supervision"):
        _result().to_supervision()
