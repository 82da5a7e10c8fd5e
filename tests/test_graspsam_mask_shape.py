"""``mask_shape``: GraspSAM's grasp branch also seeing the prompt's own predicted mask."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from graspsam.modeling.fast_paths import fast_paths
from graspsam.modeling.graspsam import GraspSAMConfig
from graspsam.modeling.registry import build_graspsam
from graspsam.modeling.serialization import CONFIG_NAME, WEIGHTS_NAME, load_graspsam, save_graspsam
from graspsam.training.config import load_config

GRASP_FIELDS = ("quality", "angle_cos", "angle_sin", "width")


def _inputs(model, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(2, 3, model.img_size, model.img_size, generator=g)
    return x, {"point_coords": torch.rand(2, 3, 1, 2, generator=g) * model.img_size}


def _loud(model) -> None:
    """A non-zero mask-shape path (its last conv starts random, but make the test independent of that)."""
    with torch.no_grad():
        for p in model.decoder.mask_shape_net.parameters():
            p.normal_(0.0, 0.5)


def test_grasp_maps_depend_on_the_mask_through_the_shape_net() -> None:
    torch.manual_seed(0)
    model = build_graspsam("graspsam_tiny_rein", mask_shape=True).eval()
    _loud(model)
    x, prompts = _inputs(model)
    with torch.no_grad():
        out = model(x, **prompts)
        with fast_paths(False):
            slow = model(x, **prompts)
        for p in model.decoder.mask_shape_net.parameters():
            p.zero_()
        off = model(x, **prompts)
    for f in GRASP_FIELDS:
        assert torch.allclose(getattr(out, f), getattr(slow, f), atol=1e-4), f
    # Silencing the shape net changes the grasp maps but not the mask.
    assert not torch.allclose(out.quality, off.quality, atol=1e-4)
    assert torch.equal(out.mask, off.mask)
    paper = build_graspsam("graspsam_tiny_rein")
    assert paper.config.mask_shape is False and not hasattr(paper.decoder, "mask_shape_net")


def test_the_grasp_loss_reaches_the_shape_net_but_not_the_mask() -> None:
    torch.manual_seed(0)
    model = build_graspsam("graspsam_tiny_rein", mask_shape=True).train()
    _loud(model)
    x, prompts = _inputs(model)
    out = model(x, **prompts)
    out.quality.square().mean().backward()
    shape_net = model.decoder.mask_shape_net
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in shape_net.parameters())
    # The mask token's MLP only makes the mask, which the shape net takes detached.
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.decoder.hf_mlp.parameters())


def test_mask_shape_travels_in_the_file_header(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = build_graspsam("graspsam_tiny_rein", mask_shape=True).eval()
    _loud(model)
    out = save_graspsam(model, tmp_path / "export", self_contained=True)
    assert json.loads((out / CONFIG_NAME).read_text())["config"]["mask_shape"] is True
    loaded = load_graspsam(out / WEIGHTS_NAME).eval()
    x, prompts = _inputs(model, seed=1)
    with torch.no_grad():
        a, b = model(x, **prompts), loaded(x, **prompts)
    assert torch.allclose(a.quality, b.quality, atol=1e-5)
    with pytest.raises(ValueError, match="mask_shape must be true or false"):
        GraspSAMConfig(mask_shape="yes")  # type: ignore[arg-type]


def test_training_config_builds_and_checks_mask_shape() -> None:
    from graspsam.training.module import build_model

    c = load_config(None, ["model.backbone=mobile_sam_sim", "model.adapter=none", "model.sam_checkpoint=null",
                           "model.mask_shape=true"])
    model = build_model(c.model)
    assert model.config.mask_shape is True and model.decoder.mask_shape_net[-1].out_channels == 32
    with pytest.raises(ValueError, match=r"model\.mask_shape is a GraspSAM option"):
        load_config(None, ["model.arch=ggcnn", "model.mask_shape=true"])
