"""``angle_quality``: GraspSAM's angle bins as per-angle grasps, each with its own quality and opening."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from decoder_paths import outputs_both_paths
from graspsam.modeling.grasp_decoder import angle_bin_centers, angle_from_bins
from graspsam.modeling.graspsam import GraspSAMConfig
from graspsam.modeling.registry import build_graspsam
from graspsam.modeling.serialization import CONFIG_NAME, WEIGHTS_NAME, load_graspsam, save_graspsam
from graspsam.structures.grasp_maps import draw_angle_bin_maps, draw_grasp_maps
from graspsam.structures.grasps import Grasps
from graspsam.training.config import LossConfig, load_config
from graspsam.training.losses import GraspLoss, angle_quality_loss


def _grasps(rows: list[tuple[float, float, float, float]]) -> Grasps:
    """(x, y, angle in degrees, opening) per grasp, jaw 4 px."""
    arr = np.asarray(rows, np.float64)
    return Grasps(center=arr[:, :2], angle=np.radians(arr[:, 2]), width=arr[:, 3], jaw=np.full(len(arr), 4.0),
                  quality=np.ones(len(arr)))


def _bins_set(q: np.ndarray, y: int, x: int) -> list[int]:
    return [int(b) for b in np.flatnonzero(q[:, y, x] > 0)]


def test_a_grasp_labels_the_bins_nearest_its_angle_on_its_centre_third() -> None:
    bins = 18
    centres = np.degrees(angle_bin_centers(bins).numpy())
    # 3 degrees: between the centres at -5 and +5, both within one bin (10 deg) of it, +15 is not.
    q, w = draw_angle_bin_maps(_grasps([(32, 32, 3.0, 30.0)]), (64, 64), bins, width_scale=64.0)
    nearest = [int(np.argmin(np.abs(centres - a))) for a in (-5, 5)]
    assert _bins_set(q, 32, 32) == nearest
    assert np.allclose(w[_bins_set(q, 32, 32), 32, 32], 30.0 / 64.0)
    # The filled region is the regression target's: the centre third of the opening, the jaw across.
    flat = draw_grasp_maps(_grasps([(32, 32, 3.0, 30.0)]), (64, 64), width_scale=64.0)
    assert np.array_equal(q.max(0) > 0, flat.quality > 0)
    assert q[:, 32, 50].sum() == 0  # outside the centre third: no bin


def test_crossing_grasps_keep_both_angles_where_the_flat_maps_keep_one() -> None:
    bins = 18
    g = _grasps([(32, 32, 0.0, 36.0), (32, 32, 90.0, 24.0)])
    q, w = draw_angle_bin_maps(g, (64, 64), bins, width_scale=64.0, overlap="narrowest")
    at = _bins_set(q, 32, 32)
    # 0 deg sits on the boundary of bins 8 and 9 (centres -5, +5); 90 deg on the wrap, bins 17 and 0.
    assert at == [0, 8, 9, 17]
    assert np.allclose(w[[8, 9], 32, 32], 36 / 64) and np.allclose(w[[0, 17], 32, 32], 24 / 64)
    flat = draw_grasp_maps(g, (64, 64), width_scale=64.0, overlap="narrowest")
    assert flat.width[32, 32] == pytest.approx(24 / 64)  # one opening survives there


def test_per_bin_openings_follow_the_overlap_rule_and_the_mask() -> None:
    g = _grasps([(32, 32, 0.0, 30.0), (32, 32, 2.0, 45.0)])  # the same bins, two openings
    _, w_last = draw_angle_bin_maps(g, (64, 64), 18, width_scale=64.0, overlap="last")
    _, w_nar = draw_angle_bin_maps(g, (64, 64), 18, width_scale=64.0, overlap="narrowest")
    assert w_last[9, 32, 32] == pytest.approx(45 / 64) and w_nar[9, 32, 32] == pytest.approx(30 / 64)
    mask = np.zeros((64, 64), bool)
    mask[:, :32] = True
    q_m, w_m = draw_angle_bin_maps(g, (64, 64), 18, width_scale=64.0, mask=mask)
    assert q_m[:, :, 33:].sum() == 0 and w_m[:, :, 33:].sum() == 0 and q_m[:, 32, 31].sum() > 0
    # Openings clip to width_scale, as the flat width map does.
    _, w_clip = draw_angle_bin_maps(_grasps([(32, 32, 0.0, 100.0)]), (64, 64), 18, width_scale=64.0)
    assert w_clip.max() == pytest.approx(1.0)


@pytest.mark.parametrize("kwargs, match", [
    ({"bins": 1}, "bins must be an integer"),
    ({"tolerance": 0.4}, "tolerance must be >= 0.5"),
    ({"width_scale": 0.0}, "width_scale must be positive"),
    ({"overlap": "first"}, "overlap must be one of"),
])
def test_bad_bin_map_arguments_are_refused(kwargs: dict, match: str) -> None:
    args = {"bins": 18, "width_scale": 64.0} | kwargs
    bins = args.pop("bins")
    with pytest.raises(ValueError, match=match):
        draw_angle_bin_maps(_grasps([(32, 32, 0.0, 30.0)]), (64, 64), bins, **args)


def test_multilabel_angle_takes_the_most_likely_bin() -> None:
    bins = 12
    centres = angle_bin_centers(bins)
    logits = torch.full((1, bins, 1, 1), -8.0)
    logits[0, 2], logits[0, 8] = 3.0, 1.0  # two valid angles; bin 2 the surer
    cos, sin = angle_from_bins(logits, multilabel=True)
    assert float(0.5 * torch.atan2(sin, cos).flatten()[0]) == pytest.approx(float(centres[2]), abs=1e-3)


def test_angle_quality_model_takes_quality_angle_and_width_from_one_bin() -> None:
    torch.manual_seed(0)
    model = build_graspsam("graspsam_tiny_rein", angle_bins=12, angle_quality=True).eval()
    with torch.no_grad():
        for p in model.decoder.bin_width_mlp.parameters():
            p.normal_(0, 0.05)
    out, slow = outputs_both_paths(model)
    s4 = model.img_size // 4
    assert out.angle_logits.shape == out.width_bins.shape == (2, 3, 12, s4, s4)
    probs = out.angle_logits.sigmoid()
    assert torch.allclose(out.quality, probs.amax(2))
    top = probs.argmax(2, keepdim=True)
    assert torch.equal(out.width, out.width_bins.gather(2, top).squeeze(2))
    assert (out.width_bins >= 0).all() and out.width_bins.amax() > 0
    cos, sin = angle_from_bins(out.angle_logits, multilabel=True)
    assert torch.equal(out.angle_cos, cos) and torch.equal(out.angle_sin, sin)
    assert torch.allclose(out.width_bins, slow.width_bins, rtol=1e-4, atol=1e-4)
    assert torch.allclose(out.quality, slow.quality, atol=1e-5)
    # Without angle_quality the bins stay a softmax over angles and have no openings.
    plain = build_graspsam("graspsam_tiny_rein", angle_bins=12)
    assert not hasattr(plain.decoder, "bin_width_mlp")
    with pytest.raises(RuntimeError, match="bin_width_mlp"):
        plain.load_state_dict(model.state_dict())


def test_angle_quality_needs_bins_and_travels_in_the_header(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="angle_quality needs angle_bins"):
        GraspSAMConfig(angle_quality=True)
    with pytest.raises(ValueError, match="angle_quality must be true or false"):
        GraspSAMConfig(angle_bins=8, angle_quality="yes")  # type: ignore[arg-type]
    torch.manual_seed(0)
    model = build_graspsam("graspsam_tiny_rein", angle_bins=8, angle_quality=True).eval()
    with torch.no_grad():
        for p in model.decoder.bin_width_mlp.parameters():
            p.normal_(0, 0.05)
    out = save_graspsam(model, tmp_path / "export", self_contained=True)
    assert json.loads((out / CONFIG_NAME).read_text())["config"]["angle_quality"] is True
    loaded = load_graspsam(out / WEIGHTS_NAME).eval()
    assert loaded.config.angle_quality and loaded.config.angle_bins == 8
    x = torch.randn(1, 3, model.img_size, model.img_size)
    coords = torch.rand(1, 2, 1, 2) * model.img_size
    with torch.no_grad():
        a, b = model(x, point_coords=coords), loaded(x, point_coords=coords)
    assert torch.allclose(a.width_bins, b.width_bins, atol=1e-5)
    assert torch.allclose(a.quality, b.quality, atol=1e-6)


def _target(h: int, bins: int) -> dict[str, torch.Tensor]:
    bin_q = torch.zeros(1, 2, bins, h, h)
    bin_q[:, :, 3:5, 8:16, 8:16] = 1.0
    bin_q[:, 1, bins - 2, 10:12, 10:12] = 1.0  # a second valid angle on part of the second prompt's grasp
    quality = bin_q.amax(2)
    return {"mask": quality.clone(), "quality": quality, "angle_cos": torch.ones_like(quality),
            "angle_sin": torch.zeros_like(quality), "width": quality * 0.3,
            "bin_quality": bin_q, "bin_width": bin_q * 0.3}


def test_the_loss_trains_per_angle_quality_and_openings() -> None:
    torch.manual_seed(0)
    bins = 12
    model = build_graspsam("graspsam_tiny_rein", angle_bins=bins, angle_quality=True).train()
    x = torch.randn(1, 3, model.img_size, model.img_size)
    out = model(x, point_coords=torch.rand(1, 2, 1, 2) * model.img_size)
    h = out.quality.shape[-1]
    target = _target(h, bins)
    cfg = LossConfig(geometry_region="grasp", width_weight=10.0, width_under_weight=4.0)
    loss = GraspLoss(cfg)(out, target)
    assert {"grasp_bin_quality", "grasp_width"} <= set(loss.terms)
    assert not {"grasp_quality", "grasp_angle_cos", "grasp_angle_bins"} & set(loss.terms)
    fg = target["mask"].reshape(2, h, h)
    expected = angle_quality_loss(out.angle_logits.reshape(2, bins, h, h),
                                  target["bin_quality"].reshape(2, bins, h, h), fg, 1.0, 0.01).mean().detach()
    assert float(loss.terms["grasp_bin_quality"]) == pytest.approx(float(expected), rel=1e-5)
    # The opening is taught per (pixel, bin) where a grasp fills that bin, too-narrow errors 4x.
    on = target["bin_quality"] > 0.5
    means = []
    for i in range(2):
        err = out.width_bins.detach()[0, i][on[0, i]] - target["bin_width"][0, i][on[0, i]]
        means.append(float(torch.where(err < 0, 4 * err.square(), err.square()).mean()))
    assert float(loss.terms["grasp_width"]) == pytest.approx(sum(means) / 2, rel=1e-5)
    loss.total.backward()
    assert model.decoder.bin_width_mlp.layers[-1].weight.grad.abs().sum() > 0
    assert model.decoder.angle_mlp.layers[-1].weight.grad.abs().sum() > 0
    # Without the per-angle targets the loss says what is missing.
    del target["bin_width"]
    with pytest.raises(ValueError, match="bin_width"):
        GraspLoss(cfg)(model(x, point_coords=torch.rand(1, 2, 1, 2) * model.img_size), target)


def test_angle_quality_loss_is_lowest_on_the_valid_angles() -> None:
    bins = 6
    target = torch.zeros(1, bins, 1, 1)
    target[0, [1, 4]] = 1.0
    fg = torch.ones(1, 1, 1)
    right = torch.full((1, bins, 1, 1), -6.0)
    right[0, [1, 4]] = 6.0
    one_mode = right.clone()
    one_mode[0, 4] = -6.0  # a softmax-style answer: one angle only
    assert float(angle_quality_loss(right, target, fg, 1.0, 0.01)) < float(
        angle_quality_loss(one_mode, target, fg, 1.0, 0.01))
    # Background pixels count bg_weight, object pixels fg_weight.
    empty = torch.zeros(1, 1, 1)
    bce = torch.nn.functional.binary_cross_entropy_with_logits(right, target, reduction="sum")
    background_only = float(angle_quality_loss(right, target, empty, 1.0, 0.01))
    assert background_only == pytest.approx(0.01 * float(bce), rel=1e-5)


def test_a_few_steps_fit_two_angles_at_one_pixel() -> None:
    """The decoder can learn a pixel with two valid angles: both bins end above the others."""
    torch.manual_seed(0)
    bins = 8
    model = build_graspsam("graspsam_tiny_rein", angle_bins=bins, angle_quality=True).train()
    x = torch.randn(1, 3, model.img_size, model.img_size)
    coords = torch.full((1, 2, 1, 2), model.img_size / 2)
    h = model.img_size // 4
    target = _target(h, bins)
    opt = torch.optim.Adam([p for _, p in model.trainable_parameters()], lr=3e-3)
    crit = GraspLoss(LossConfig(geometry_region="grasp"))
    for _ in range(60):
        opt.zero_grad()
        crit(model(x, point_coords=coords), target).total.backward()
        opt.step()
    with torch.no_grad():
        probs = model.eval()(x, point_coords=coords).angle_logits.sigmoid()[0, 1, :, 11, 11]
    others = [b for b in range(bins) if b not in (3, 4, bins - 2)]
    assert min(float(probs[3]), float(probs[4]), float(probs[bins - 2])) > 0.5 > float(probs[others].max())


def test_training_config_and_transform_give_the_per_angle_targets() -> None:
    from graspsam.training.datamodule import default_transform
    from graspsam.training.module import build_model

    c = load_config(None, ["model.backbone=mobile_sam_sim", "model.adapter=none", "model.sam_checkpoint=null",
                           "model.angle_bins=18", "model.angle_quality=true", "data.map_overlap=narrowest"])
    model = build_model(c.model)
    assert model.config.angle_quality and model.decoder.bin_width_mlp.layers[-1].out_features == 32 * 18
    transform = default_transform(c, model)
    size = int(model.img_size)
    image = np.zeros((size, size, 3), np.uint8)
    mask = np.zeros((size, size), bool)
    mask[100:160, 90:170] = True
    grasps = _grasps([(130, 130, 0.0, 70.0), (130, 130, 90.0, 50.0)])
    sample = {"image": image, "mask": mask, "grasps": grasps, "depth": None, "key": "k", "id": "k"}
    out = transform(sample, np.random.default_rng(0), "box")
    assert out["bin_quality"].shape == out["bin_width"].shape == (1, 18, size // 4, size // 4)
    assert torch.equal(out["bin_quality"].amax(1), out["quality"])
    with pytest.raises(ValueError, match=r"model\.angle_quality needs angle_bins"):
        load_config(None, ["model.angle_quality=true"])
    with pytest.raises(ValueError, match=r"model\.angle_quality is a GraspSAM option"):
        load_config(None, ["model.arch=ggcnn", "model.angle_quality=true"])
    assert math.isclose(float(out["bin_width"].max()), 70.0 / model.width_scale, rel_tol=1e-6)


@pytest.mark.parametrize("options", [{}, {"angle_bins": 8}, {"angle_bins": 8, "angle_quality": True}])
def test_every_trainable_parameter_gets_a_gradient(options: dict) -> None:
    """DDP all-reduces every parameter that requires a gradient: a head whose maps the bins replace
    must not be left waiting for one (it is frozen instead)."""
    torch.manual_seed(0)
    model = build_graspsam("graspsam_tiny_rein", **options).train()
    x = torch.randn(1, 3, model.img_size, model.img_size)
    out = model(x, point_coords=torch.rand(1, 2, 1, 2) * model.img_size)
    target = _target(out.quality.shape[-1], 8)
    GraspLoss(LossConfig(geometry_region="grasp"))(out, target).total.backward()
    idle = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not idle
    frozen = {n for n, p in model.decoder.named_parameters() if not p.requires_grad}
    if not options:
        assert not frozen
    else:
        assert "grasp_header.angle_cos.weight" in frozen and ("grasp_header.quality.weight" in frozen) == (
            "angle_quality" in options)
