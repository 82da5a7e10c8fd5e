"""Config: paper defaults, YAML + overrides, clear errors; losses: weights, empty-mask guards."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from graspsam.training.config import TrainConfig, apply_overrides, load_config
from graspsam.training.losses import GraspLoss, masked_mse

CONFIGS = sorted((Path(__file__).parents[1] / "configs").glob("*.yaml"))


def test_defaults_are_the_paper_recipe():
    c = TrainConfig()
    assert (c.loss.mask_weight, c.loss.grasp_weight, c.loss.fg_weight, c.loss.bg_weight) == (
        2.0,
        1.0,
        1.0,
        0.01,
    )
    assert c.loss.mask_loss == "mse" and c.optim.lr == 1e-5 and c.optim.scheduler == "cosine"
    assert (c.trainer.batch_size, c.trainer.epochs, c.prompt.train) == (8, 50, "10points")
    assert c.model.graspsam_name == "graspsam_efficient_sam_vitt_rein"


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_shipped_configs_load(path):
    assert load_config(path).validate()


def test_overrides_aliases_and_types():
    c = apply_overrides(
        TrainConfig(),
        [
            "lr=3e-5",
            "epochs=2",
            "dataset=[jacquard:/a, grasp-anything:/b]",
            "precision=bf16-mixed",
            "trainer.devices=2",
            "adapter=none",
            "trainer.cache_features=false",
            "model.img_size=512",
        ],
    )
    assert c.optim.lr == 3e-5 and c.trainer.epochs == 2 and c.trainer.precision == "bf16-mixed"
    assert c.data.datasets == ["jacquard:/a", "grasp-anything:/b"] and c.trainer.devices == 2
    assert c.model.adapter == "none" and c.trainer.cache_features is False and c.model.img_size == 512


def test_fusion_dim_overrides_the_registered_decoder_width():
    from graspsam.training.module import build_model

    c = load_config(None, ["model.backbone=tiny", "model.adapter=none", "model.sam_checkpoint=null",
                           "model.fusion_dim=24"])
    model = build_model(c.model)
    assert model.config.fusion_dim == 24
    assert model.decoder.compress_vit_feat_g[0].out_channels == 24
    default = build_model(load_config(None, ["model.backbone=tiny", "model.adapter=none",
                                             "model.sam_checkpoint=null"]).model)
    assert default.config.fusion_dim == 16  # the registered graspsam_tiny_none's
    with pytest.raises(ValueError, match=r"model\.fusion_dim"):
        load_config(None, ["model.arch=ggcnn", "model.fusion_dim=64"])
    with pytest.raises(ValueError, match=r"model\.fusion_dim"):
        load_config(None, ["model.fusion_dim=0"])


@pytest.mark.parametrize(
    "override, match",
    [
        ("optim.lrr=1", "unknown config key"),
        ("epochs=two", "trainer.epochs must be int"),
        ("prompt=7points", "prompt.train"),
        ("precision=8", "precision"),
        ("dataset=[jacquard]", "FORMAT:ROOT"),
        ("nokey", "key=value"),
    ],
)
def test_bad_overrides_name_the_key(override, match):
    with pytest.raises(ValueError, match=match):
        load_config(None, [override])


def test_bad_yaml_key_names_the_file(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("trainer: {epoch: 3}\n")
    with pytest.raises(ValueError, match=r"c.yaml.*trainer.epoch"):
        load_config(f)


@dataclass
class Out:
    quality: torch.Tensor
    angle_cos: torch.Tensor
    angle_sin: torch.Tensor
    width: torch.Tensor
    mask: torch.Tensor | None = None


def _target(mask):
    z = torch.zeros_like(mask)
    return {"mask": mask, "quality": z, "angle_cos": z, "angle_sin": z, "width": z}


def test_grasp_loss_weights_foreground_and_background():
    mask = torch.zeros(1, 1, 4, 4)
    mask[..., :2, :] = 1
    err = torch.zeros(1, 1, 4, 4)
    err[..., :2, :] = 1.0  # error 1 on the object
    pred = Out(err, err, err, err)
    fg = GraspLoss()(pred, _target(mask)).terms["grasp"]
    assert fg.item() == pytest.approx(4 * 1.0)  # four maps, weight 1
    pred_bg = Out(1 - err, 1 - err, 1 - err, 1 - err)  # error 1 off the object
    bg = GraspLoss()(pred_bg, _target(mask)).terms["grasp"]
    assert bg.item() == pytest.approx(4 * 0.01)


def test_geometry_region_grasp_supervises_angle_and_width_only_on_grasp_pixels():
    from graspsam.training.config import LossConfig

    mask = torch.zeros(1, 1, 4, 4)
    mask[..., :2, :] = 1  # the object: rows 0-1
    q = torch.zeros(1, 1, 4, 4)
    q[..., 0, :2] = 1  # a grasp fills two of its pixels, angle target 0.5 rad there
    target = {"mask": mask, "quality": q, "angle_cos": torch.where(q > 0, 0.54, 1.0),
              "angle_sin": torch.where(q > 0, 0.84, 0.0), "width": q * 0.3}
    # Right on the grasp pixels, wrong (value 0.5) on the rest of the object and the background.
    cos = torch.where(q > 0, 0.54, 0.5)
    sin = torch.where(q > 0, 0.84, 0.5)
    width = torch.where(q > 0, 0.3, 0.5)
    pred = Out(q, cos, sin, width)
    on_grasp = GraspLoss(LossConfig(geometry_region="grasp"))(pred, target).terms
    on_object = GraspLoss(LossConfig())(pred, target).terms
    for key in ("grasp_angle_cos", "grasp_angle_sin", "grasp_width"):
        assert on_grasp[key].item() == pytest.approx(0.0, abs=1e-7)
        assert on_object[key].item() > 0.01
    assert on_grasp["grasp_quality"].item() == on_object["grasp_quality"].item() == 0.0
    # No grasp pixel at all (an object without a positive trial): geometry terms are 0, not NaN.
    empty = GraspLoss(LossConfig(geometry_region="grasp"))(pred, {**target, "quality": q * 0}).terms
    assert empty["grasp_angle_cos"].item() == 0.0 and torch.isfinite(empty["total"])
    with pytest.raises(ValueError, match="geometry_region"):
        GraspLoss(LossConfig(geometry_region="mask"))
    with pytest.raises(ValueError, match=r"loss\.geometry_region"):
        load_config(None, ["loss.geometry_region=everywhere"])


def test_width_under_weight_counts_too_narrow_openings_more():
    from graspsam.training.config import LossConfig

    mask = torch.ones(1, 1, 2, 2)
    q = torch.ones(1, 1, 2, 2)
    target = {"mask": mask, "quality": q, "angle_cos": q, "angle_sin": q * 0, "width": q * 0.5}

    def width_term(width: float, under: float) -> float:
        pred = Out(q, q, q * 0, torch.full_like(q, width))
        cfg = LossConfig(geometry_region="grasp", width_under_weight=under)
        return GraspLoss(cfg)(pred, target).terms["grasp_width"].item()

    assert width_term(0.4, 1.0) == pytest.approx(0.01) == pytest.approx(width_term(0.6, 1.0))
    assert width_term(0.4, 4.0) == pytest.approx(0.04)  # narrower than the target: 4x
    assert width_term(0.6, 4.0) == pytest.approx(0.01)  # wider: unchanged
    # Minimising it settles above the mean of the targets: at the 0.8 expectile of {0.2, 0.8}, 0.68.
    two = {**target, "width": torch.tensor([0.2, 0.8]).view(1, 1, 2, 1).expand(1, 1, 2, 2)}
    shared = torch.zeros((), requires_grad=True)
    opt = torch.optim.SGD([shared], lr=0.2)
    cfg = LossConfig(geometry_region="grasp", width_under_weight=4.0)
    for _ in range(300):
        opt.zero_grad()
        GraspLoss(cfg)(Out(q, q, q * 0, shared.expand(1, 1, 2, 2)), two).total.backward()
        opt.step()
    assert shared.item() == pytest.approx(0.68, abs=1e-3)
    with pytest.raises(ValueError, match=r"loss\.width_under_weight"):
        load_config(None, ["loss.width_under_weight=0"])


def test_quality_rank_term_asks_the_top_pixel_to_be_a_grasp_pixel():
    from graspsam.training.config import LossConfig
    from graspsam.training.losses import quality_rank_loss

    positive = torch.zeros(1, 4, 4)
    positive[0, 0, :2] = 1  # two grasp pixels
    # The value is -log(softmax mass on the positives): log(16 / 2) when the map is flat.
    flat = quality_rank_loss(torch.zeros(1, 4, 4), positive, 0.1)
    assert flat.item() == pytest.approx(torch.log(torch.tensor(8.0)).item(), abs=1e-6)
    # A negative pixel above the positives costs more than the reverse order of the same values.
    wrong, right = torch.full((1, 4, 4), 0.5), torch.full((1, 4, 4), 0.5)
    wrong[0, 3, 3], right[0, 0, 0] = 1.0, 1.0
    assert quality_rank_loss(wrong, positive, 0.1) > 4 * quality_rank_loss(right, positive, 0.1)
    # Descending it moves the top of the map onto a positive; MSE on the same flat target does not
    # care which of two equal plateaus is higher.
    q = wrong.clone().requires_grad_(True)
    opt = torch.optim.SGD([q], lr=0.05)
    for _ in range(50):
        opt.zero_grad()
        quality_rank_loss(q, positive, 0.1).sum().backward()
        opt.step()
    assert positive.flatten()[q.detach().flatten().argmax()] == 1
    # No positive pixel: 0 and a zero, finite gradient (not NaN).
    p = torch.rand(2, 4, 4, requires_grad=True)
    none = quality_rank_loss(p, torch.zeros(2, 4, 4), 0.1)
    none.sum().backward()
    assert none.tolist() == [0.0, 0.0] and torch.equal(p.grad, torch.zeros_like(p))

    mask = torch.ones(1, 1, 4, 4)
    target = {**_target(mask), "quality": positive.view(1, 1, 4, 4)}
    pred = Out(wrong.view(1, 1, 4, 4), mask, mask * 0, mask * 0)
    off = GraspLoss(LossConfig())(pred, target).terms
    on = GraspLoss(LossConfig(quality_rank_weight=0.5))(pred, target).terms
    assert "grasp_rank" not in off
    assert on["grasp"].item() == pytest.approx(off["grasp"].item() + 0.5 * on["grasp_rank"].item(), rel=1e-6)
    for bad in ("loss.quality_rank_weight=-1", "loss.quality_rank_temperature=0"):
        with pytest.raises(ValueError, match=r"loss\.quality_rank"):
            load_config(None, [bad])


def test_losses_never_nan_on_empty_or_full_masks():
    for mask in (torch.zeros(2, 1, 4, 4), torch.ones(2, 1, 4, 4)):
        p = torch.rand(2, 1, 4, 4, requires_grad=True)
        for mode in ("mse", "dice_bce"):
            from graspsam.training.config import LossConfig

            loss = GraspLoss(LossConfig(mask_loss=mode))(Out(p, p, p, p, mask=p * 3), _target(mask))
            assert torch.isfinite(loss.total)
            loss.total.backward()
            assert torch.isfinite(p.grad).all()
    assert masked_mse(torch.ones(1, 2, 2), torch.zeros(1, 2, 2), torch.zeros(1, 2, 2)).item() == 0.0


def test_mask_loss_total_uses_lambda_one():
    mask = torch.ones(1, 1, 4, 4)
    z = torch.zeros(1, 1, 4, 4)
    logits = torch.full((1, 1, 4, 4), -50.0)  # sigmoid ~ 0 against a full mask: MSE 1
    out = GraspLoss()(Out(z, z, z, z, mask=logits), {**_target(mask), "angle_cos": z})
    assert out.terms["mask"].item() == pytest.approx(1.0, abs=1e-6)
    assert out.total.item() == pytest.approx(2.0 * 1.0 + out.terms["grasp"].item(), abs=1e-6)


def test_validation_success_of_target_maps_is_one_and_of_shifted_maps_zero():
    from graspsam.structures.grasp_maps import draw_grasp_maps
    from graspsam.structures.grasps import Grasps
    from graspsam.training.module import GraspModule

    s, h = 256, 64
    grasps = [Grasps([[100 + 20 * i, 120]], 0.5, 60.0, 20.0, 1.0) for i in range(3)]
    maps = [draw_grasp_maps(g, (h, h), width_scale=s / 2, stride=4).as_tensors() for g in grasps]
    fields = {k: torch.stack([m[k] for m in maps])[:, None] for k in maps[0]}
    pred = Out(**fields)
    batch = {"image": torch.zeros(3, 3, s, s), "grasps": grasps}
    module = GraspModule(TrainConfig(), model=torch.nn.Linear(1, 1))
    assert module.validation_success(pred, batch) == 1.0
    shifted = Out(**{k: torch.roll(v, 12, dims=-1) for k, v in fields.items()})
    assert module.validation_success(shifted, batch) == 0.0


# Keys of options earlier versions had, at the defaults their run configs and checkpoints hold.
REMOVED_DEFAULTS = {
    "model": {"early_strides": [16], "angle_bins": 0, "angle_quality": False, "mask_shape": False},
    "data": {"zoom": 0.0, "zoom_min_side": 64, "zoom_prob": 0.5},
    "loss": {"angle_bin_weight": 1.0},
}
REMOVED_SET = [("model", "early_strides", [16, 4]), ("model", "angle_bins", 18),
               ("model", "angle_quality", True), ("model", "mask_shape", True), ("data", "zoom", 2.0),
               ("data", "zoom_min_side", 32), ("data", "zoom_prob", 0.7), ("loss", "angle_bin_weight", 2.0)]


def test_removed_keys_are_read_at_their_defaults(tmp_path):
    import yaml

    default = load_config(None)
    path = tmp_path / "old.yaml"
    path.write_text(yaml.safe_dump({**REMOVED_DEFAULTS, "model": {**REMOVED_DEFAULTS["model"],
                                                                  "early_strides": None}}))
    assert load_config(path) == default
    saved = TrainConfig().to_dict()  # a training checkpoint's config, as an earlier version wrote it
    for section, keys in REMOVED_DEFAULTS.items():
        saved[section].update(keys)
    assert TrainConfig.from_dict(saved) == TrainConfig()
    assert load_config(None, ["data.zoom=0", "model.angle_bins=0", "model.early_strides=[16]"]) == default


@pytest.mark.parametrize(("section", "key", "value"), REMOVED_SET,
                         ids=[f"{s}.{k}" for s, k, _ in REMOVED_SET])
def test_removed_keys_set_to_another_value_are_refused(tmp_path, section, key, value):
    import re

    import yaml

    message = re.escape(f"'{section}.{key}' is {value!r}") + ".*option was removed.*default_model_experiments"
    path = tmp_path / "old.yaml"
    path.write_text(yaml.safe_dump({section: {key: value}}))
    with pytest.raises(ValueError, match=message):
        load_config(path)
    with pytest.raises(ValueError, match=message):
        load_config(None, [f"{section}.{key}={yaml.safe_dump(value, default_flow_style=True).strip()}"])


def test_bf16_on_a_cpu_without_bf16_units_is_warned(monkeypatch):
    import graspsam.modeling.fused_ops as fused_ops
    from graspsam.training.config import bf16_cpu_warning

    monkeypatch.setattr(fused_ops, "cpu_bf16_supported", lambda: False)
    msg = bf16_cpu_warning("bf16-mixed", "cpu")
    assert msg is not None and "bf16-mixed" in msg and "precision 32" in msg
    assert bf16_cpu_warning("bf16-true", "cpu") is not None
    assert bf16_cpu_warning("32", "cpu") is None
    assert bf16_cpu_warning("16-mixed", "cpu") is None
    assert bf16_cpu_warning("bf16-mixed", "gpu") is None  # the GPU's own bfloat16
    monkeypatch.setattr(fused_ops, "cpu_bf16_supported", lambda: True)
    assert bf16_cpu_warning("bf16-mixed", "cpu") is None
