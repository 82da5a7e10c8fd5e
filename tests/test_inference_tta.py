"""Test-time augmentation: the 8 symmetries of the model input, mapped back and averaged."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from graspsam.data.transforms import dihedral_sample
from graspsam.inference.predictor import GraspPredictor
from graspsam.structures.dihedral import DIHEDRAL, dihedral_points, undo_dihedral_maps
from graspsam.structures.grasp_maps import draw_grasp_maps
from graspsam.structures.grasps import Grasps, wrap_angle
from inference_standin import StandInGraspSAM


@pytest.mark.parametrize("d", range(DIHEDRAL))
def test_dihedral_points_follow_the_image(d):
    size = 9
    rng = np.random.default_rng(d)
    for x, y in rng.integers(0, size, (5, 2)):
        image = np.zeros((size, size, 3), np.uint8)
        image[y, x] = 255
        moved = dihedral_sample({"image": image, "grasps": Grasps.empty()}, d)["image"][..., 0]
        ys, xs = np.nonzero(moved)
        got = dihedral_points(torch.tensor([[float(x), float(y)]]), d, size)[0]
        assert (float(got[0]), float(got[1])) == (xs[0], ys[0])


@pytest.mark.parametrize("d", range(DIHEDRAL))
def test_undone_maps_equal_the_maps_of_the_untransformed_grasps(d):
    # Maps drawn from grasps under symmetry d (the training labels' path: dihedral_sample moves the
    # grasps and their angles) come back, by undo_dihedral_maps alone, as the original grasps' maps.
    size, stride = 32, 1.0
    grasps = Grasps(np.array([[10.0, 12.0], [20.0, 21.0]]), np.array([0.3, -1.1]), np.array([9.0, 7.0]),
                    np.array([4.0, 4.0]), 1.0)
    sample = {"image": np.zeros((size, size, 3), np.uint8), "grasps": grasps}

    def maps(g: Grasps) -> dict[str, torch.Tensor]:
        return draw_grasp_maps(g, (size, size), width_scale=16.0, stride=stride).as_tensors()

    ref = maps(grasps)
    back = undo_dihedral_maps(maps(dihedral_sample(sample, d)["grasps"]), d)
    inside = (ref["quality"] > 0) & (back["quality"] > 0)
    union = (ref["quality"] > 0) | (back["quality"] > 0)
    assert inside.sum() / union.sum() > 0.8  # the same pixels, up to the rasteriser's edges
    for name in ("angle_cos", "angle_sin", "width"):
        torch.testing.assert_close(back[name][inside], ref[name][inside], atol=1e-5, rtol=0)
    assert ref["angle_sin"][inside].abs().max() > 0.5  # a sign error in sin would show


def test_tta_keeps_a_prompted_peak_at_the_prompt_and_encodes_eight_times():
    model = StandInGraspSAM()
    encodes = []
    encode = model.encode_image
    model.encode_image = lambda x: encodes.append(1) or encode(x)
    pred = GraspPredictor(model, tta=True)
    image = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    pred.set_image(image)
    assert len(encodes) == DIHEDRAL
    for prompt in ({"point_coords": [[40.0, 18.0]], "point_labels": [1]}, {"box": [30, 10, 50, 26]}):
        res = pred.predict(**prompt, top_k=1)
        cx, cy = res.grasps.center[0]
        target = (40.0, 18.0)
        assert abs(cx - target[0]) <= 4 and abs(cy - target[1]) <= 4
        assert res.mask[18, 40]
    assert len(model.decode_calls) == 2 * DIHEDRAL


def test_tta_prediction_turns_with_the_image():
    # Averaged over the whole group, the prediction for a turned image is the turned prediction
    # (the 8 forward passes are the same ones, in another order), whatever the model.
    from graspsam.modeling.registry import build_graspsam

    torch.manual_seed(0)
    model = build_graspsam("graspsam_tiny_rein").eval()
    s = model.img_size
    pred = GraspPredictor(model, tta=True, decoder_batch_size=None)
    image = np.random.default_rng(1).integers(0, 256, (s, s, 3), dtype=np.uint8)
    click = torch.tensor([[70.0, 41.0], [75.0, 44.0]])
    results = []
    for d in (0, 1, 6):
        turned = dihedral_sample({"image": image, "grasps": Grasps.empty()}, d)["image"]
        pred.set_image(np.ascontiguousarray(turned))
        pts = dihedral_points(click, d, s).numpy()
        results.append(pred.predict(point_coords=pts, point_labels=[1, 1], top_k=1))
    base = results[0]
    assert len(base.grasps) == 1
    for d, res in zip((1, 6), results[1:]):
        expected = dihedral_sample({"image": image, "grasps": base.grasps}, d)["grasps"]
        np.testing.assert_allclose(res.grasps.center, expected.center, atol=1e-3)
        assert abs(wrap_angle(res.grasps.angle - expected.angle)[0]) < 1e-3
        np.testing.assert_allclose(res.grasps.width, expected.width, rtol=1e-4)
        mask = {"image": base.mask[..., None].astype(np.uint8), "grasps": Grasps.empty()}
        turned_mask = dihedral_sample(mask, d)["image"][..., 0].astype(bool)
        assert (res.mask == turned_mask).mean() > 0.999
    plain = GraspPredictor(model, decoder_batch_size=None)
    plain.set_image(image)
    plain_quality = plain.predict(point_coords=click.numpy(), point_labels=[1, 1]).maps["quality"]
    assert not np.allclose(plain_quality, base.maps["quality"])  # the average is not the plain pass


def test_the_graspsam_detector_passes_tta_on():
    from graspsam.inference.detector_registry import build_detector

    det = build_detector("graspsam", model="graspsam_tiny_rein", tta=True)
    assert det.predictor.tta and det.name.endswith("+tta")
    assert not build_detector("graspsam", model="graspsam_tiny_rein").predictor.tta
