"""``angle_bins``: GraspSAM classifying the grasp angle per pixel instead of regressing cos 2t, sin 2t."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from decoder_paths import outputs_both_paths
from graspsam.modeling.grasp_decoder import angle_bin_centers, angle_from_bins
from graspsam.modeling.graspsam import GraspSAMConfig
from graspsam.modeling.registry import build_graspsam
from graspsam.modeling.serialization import CONFIG_NAME, WEIGHTS_NAME, load_graspsam, save_graspsam
from graspsam.training.config import LossConfig, load_config
from graspsam.training.losses import GraspLoss, angle_bin_loss


def _logits_at(bins: int, probs: dict[int, float]) -> torch.Tensor:
    """``[1, bins, 1, 1]`` logits whose softmax puts ``probs`` on the given bins (the rest shares 1e-6)."""
    p = torch.full((bins,), 1e-6)
    for k, v in probs.items():
        p[k] = v
    return p.log().view(1, bins, 1, 1)


def _angle(cos: torch.Tensor, sin: torch.Tensor) -> float:
    return float(0.5 * torch.atan2(sin, cos).flatten()[0])


def test_bin_centres_cover_the_half_turn() -> None:
    c = angle_bin_centers(18)
    assert torch.allclose(c[0], torch.tensor(-math.pi / 2 + math.pi / 36))
    assert torch.allclose(c[1:] - c[:-1], torch.full((17,), math.pi / 18))


def test_angle_from_bins_takes_the_likelier_mode_not_the_mean() -> None:
    bins = 18
    centres = angle_bin_centers(bins)
    cos, sin = angle_from_bins(_logits_at(bins, {4: 1.0}))
    assert _angle(cos, sin) == pytest.approx(float(centres[4]), abs=1e-5)
    assert float(cos.square() + sin.square()) == pytest.approx(1.0, abs=1e-5)
    # Two modes 90 degrees apart (bins 0 and 9): the mean of their doubled-angle vectors is ~0 and
    # its angle meaningless; the decoder must return the likelier mode.
    cos, sin = angle_from_bins(_logits_at(bins, {0: 0.55, 9: 0.45}))
    assert _angle(cos, sin) == pytest.approx(float(centres[0]), abs=1e-4)
    # Equal mass on two neighbours: the boundary between them (sub-bin precision).
    cos, sin = angle_from_bins(_logits_at(bins, {6: 0.5, 7: 0.5}))
    assert _angle(cos, sin) == pytest.approx(float(centres[6] + centres[7]) / 2, abs=1e-4)
    # Neighbours wrap around the half turn: bins 0 and 17 meet at +-90 degrees.
    cos, sin = angle_from_bins(_logits_at(bins, {0: 0.5, 17: 0.5}))
    assert abs(_angle(cos, sin)) == pytest.approx(math.pi / 2, abs=1e-4)


def test_angle_bin_loss_is_lowest_at_the_target_bin_and_wraps() -> None:
    bins = 12
    centres = angle_bin_centers(bins)
    target = torch.tensor([[[float(centres[3])]]])  # [N, H, W]
    cos, sin = torch.cos(2 * target), torch.sin(2 * target)
    ones = torch.ones_like(target)
    losses = [float(angle_bin_loss(_logits_at(bins, {k: 0.99}), cos, sin, ones)) for k in range(bins)]
    assert min(range(bins), key=losses.__getitem__) == 3
    assert losses[2] < losses[0] and losses[4] < losses[6]  # nearer bins cost less
    # A target at +89.5 degrees is next to bin 0 (-90 + 7.5) as well as to the last bin.
    edge = torch.tensor([[[math.radians(89.5)]]])
    at0 = angle_bin_loss(_logits_at(bins, {0: 0.99}), torch.cos(2 * edge), torch.sin(2 * edge), ones)
    at6 = angle_bin_loss(_logits_at(bins, {6: 0.99}), torch.cos(2 * edge), torch.sin(2 * edge), ones)
    assert float(at0) < float(at6)
    # No selected pixel: exactly 0.
    assert float(angle_bin_loss(_logits_at(bins, {0: 0.99}), cos, sin, torch.zeros_like(target))) == 0.0


def test_bins_model_outputs_logits_and_the_angle_they_pick() -> None:
    torch.manual_seed(0)
    model = build_graspsam("graspsam_tiny_rein", angle_bins=12).eval()
    out, slow = outputs_both_paths(model)
    s4 = model.img_size // 4
    assert out.angle_logits.shape == (2, 3, 12, s4, s4)
    assert out.angle_cos.shape == (2, 3, s4, s4)
    cos, sin = angle_from_bins(out.angle_logits)
    assert torch.equal(out.angle_cos, cos) and torch.equal(out.angle_sin, sin)
    assert torch.allclose(out.angle_logits, slow.angle_logits, atol=1e-4)
    paper = build_graspsam("graspsam_tiny_rein")
    assert paper.config.angle_bins == 0 and not hasattr(paper.decoder, "angle_token")
    assert outputs_both_paths(paper.eval())[0].angle_logits is None
    # A bins model's weights are not a paper model's, and the error says which keys.
    with pytest.raises(RuntimeError, match="angle_"):
        paper.load_state_dict(model.state_dict())


@pytest.mark.parametrize("bad", [1, 3, -2, True, 4.0])
def test_bad_angle_bins_are_refused(bad: object) -> None:
    with pytest.raises(ValueError, match="angle_bins must be 0"):
        GraspSAMConfig(angle_bins=bad)  # type: ignore[arg-type]


def test_angle_bins_travel_in_the_file_header(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = build_graspsam("graspsam_tiny_rein", angle_bins=8).eval()
    with torch.no_grad():
        model.decoder.angle_token.weight.normal_()
    out = save_graspsam(model, tmp_path / "export", self_contained=True)
    assert json.loads((out / CONFIG_NAME).read_text())["config"]["angle_bins"] == 8
    loaded = load_graspsam(out / WEIGHTS_NAME).eval()
    assert loaded.config.angle_bins == 8
    x = torch.randn(1, 3, model.img_size, model.img_size)
    coords = torch.rand(1, 2, 1, 2) * model.img_size
    with torch.no_grad():
        a, b = model(x, point_coords=coords), loaded(x, point_coords=coords)
    assert torch.allclose(a.angle_logits, b.angle_logits, atol=1e-5)


def test_the_loss_trains_the_bins_in_place_of_cos_and_sin() -> None:
    torch.manual_seed(0)
    model = build_graspsam("graspsam_tiny_rein", angle_bins=12).train()
    x = torch.randn(1, 3, model.img_size, model.img_size)
    out = model(x, point_coords=torch.rand(1, 2, 1, 2) * model.img_size)
    h = out.quality.shape[-1]
    quality = torch.zeros(1, 2, h, h)
    quality[..., 8:16, 8:16] = 1.0
    theta = torch.full((1, 2, h, h), 0.6)
    target = {"mask": quality.clone(), "quality": quality, "angle_cos": torch.cos(2 * theta),
              "angle_sin": torch.sin(2 * theta), "width": quality * 0.3}
    terms = GraspLoss(LossConfig(geometry_region="object"))(out, target).terms
    assert "grasp_angle_bins" in terms and "grasp_angle_cos" not in terms and "grasp_angle_sin" not in terms
    pixels = quality.reshape(2, h, h)
    expected = angle_bin_loss(out.angle_logits.reshape(2, 12, h, h), torch.cos(2 * theta).reshape(2, h, h),
                              torch.sin(2 * theta).reshape(2, h, h), pixels).mean().detach()
    assert float(terms["grasp_angle_bins"]) == pytest.approx(float(expected), rel=1e-5)
    heavy = GraspLoss(LossConfig(angle_bin_weight=3.0))(out, target)
    light = GraspLoss(LossConfig(angle_bin_weight=1.0))(out, target)
    assert float(heavy.terms["grasp"] - light.terms["grasp"]) == pytest.approx(2 * float(expected), rel=1e-4)
    heavy.total.backward()
    assert model.decoder.angle_token.weight.grad.abs().sum() > 0


def test_training_config_builds_and_checks_angle_bins() -> None:
    from graspsam.training.module import build_model

    c = load_config(None, ["model.backbone=mobile_sam_sim", "model.adapter=none", "model.sam_checkpoint=null",
                           "model.angle_bins=18"])
    model = build_model(c.model)
    assert model.config.angle_bins == 18 and model.decoder.angle_mlp.layers[-1].out_features == 32 * 18
    with pytest.raises(ValueError, match=r"model\.angle_bins must be 0"):
        load_config(None, ["model.angle_bins=2"])
    with pytest.raises(ValueError, match=r"model\.angle_bins is a GraspSAM option"):
        load_config(None, ["model.arch=ggcnn", "model.angle_bins=8"])
    with pytest.raises(ValueError, match=r"loss\.angle_bin_weight"):
        load_config(None, ["loss.angle_bin_weight=-1"])
