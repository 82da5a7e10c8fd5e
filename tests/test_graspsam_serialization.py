"""Saving and loading GraspSAM: trainable-only (+ official SAM file) and self-contained exports."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from graspsam.modeling.graspsam import GraspSAM
from graspsam.modeling.registry import build_graspsam
from graspsam.modeling.serialization import (
    CONFIG_NAME,
    WEIGHTS_NAME,
    CheckpointError,
    load_graspsam,
    save_graspsam,
)


def perturbed(model: GraspSAM, seed: int) -> GraspSAM:
    """Move every trainable parameter off its initial value, as training would."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, p in model.trainable_parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.01)
    return model


def outputs(model: GraspSAM) -> dict[str, torch.Tensor]:
    s = model.img_size
    g = torch.Generator().manual_seed(3)
    x = torch.randn(1, 3, s, s, generator=g)
    with torch.no_grad():
        return model.eval()(x, torch.rand(1, 2, 3, 2, generator=g) * s).as_dict()


def assert_same_outputs(a: GraspSAM, b: GraspSAM) -> None:
    oa, ob = outputs(a), outputs(b)
    for k in oa:
        assert torch.equal(oa[k], ob[k]), k


def write_sam_checkpoint(model: GraspSAM, path: Path) -> Path:
    """An official-layout SAM file (flat state dict) holding this model's frozen SAM weights."""
    torch.save(model.sam.state_dict(), path)
    return path


@pytest.mark.parametrize("backbone", ["mobile_sam_tiny", "efficient_sam_tiny"])
def test_trainable_only_round_trip_with_sam_checkpoint(tmp_path: Path, backbone: str) -> None:
    # A SAM that differs from the default random init, as a real pretrained checkpoint would.
    model = perturbed(build_graspsam("graspsam_tiny_rein", backbone=backbone, seed=7), seed=1)
    sam_file = write_sam_checkpoint(model, tmp_path / "sam.pt")
    out = save_graspsam(model, tmp_path / "run")
    tensors = load_file(str(out / WEIGHTS_NAME))
    # Only what trains is stored: exactly the adapter and decoder parameters.
    assert set(tensors) == {n for n, _ in model.trainable_parameters()}
    header = json.loads((out / CONFIG_NAME).read_text())
    assert header["contents"] == "trainable" and header["config"]["backbone"] == backbone

    loaded = load_graspsam(out, sam_checkpoint=sam_file)
    assert loaded.config == model.config
    assert_same_outputs(model, loaded)
    # The model file alone works too (config in the safetensors header).
    assert_same_outputs(model, load_graspsam(out / WEIGHTS_NAME, sam_checkpoint=sam_file))


def test_self_contained_round_trip_needs_nothing_else(tmp_path: Path) -> None:
    model = perturbed(build_graspsam("graspsam_tiny_lora", seed=3), seed=2)
    with torch.no_grad():  # make SAM's weights differ from any default build
        next(model.sam.parameters()).add_(0.5)
    out = save_graspsam(model, tmp_path / "export", self_contained=True)
    assert any(k.startswith("sam.") for k in load_file(str(out / WEIGHTS_NAME)))
    loaded = load_graspsam(out / WEIGHTS_NAME)
    assert_same_outputs(model, loaded)
    for (na, pa), (nb, pb) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert na == nb and torch.equal(pa, pb)
    with pytest.raises(ValueError, match="self-contained"):
        load_graspsam(out, sam_checkpoint=tmp_path / "sam.pt")


def test_wrong_sam_checkpoint_is_refused(tmp_path: Path) -> None:
    model = build_graspsam("graspsam_tiny_none", seed=0)
    out = save_graspsam(perturbed(model, 0), tmp_path / "run")
    other = build_graspsam("graspsam_tiny_none", seed=5)  # a different "official" SAM
    wrong = write_sam_checkpoint(other, tmp_path / "other_sam.pt")
    with pytest.raises(CheckpointError, match="different frozen SAM"):
        load_graspsam(out, sam_checkpoint=wrong)
    # Explicitly allowed: loads, but with the other SAM's weights.
    loaded = load_graspsam(out, sam_checkpoint=wrong, check_sam=False)
    assert torch.equal(next(loaded.sam.parameters()), next(other.sam.parameters()))
    # Trained on the seed-0 random SAM, which the default (no checkpoint) build reproduces.
    assert_same_outputs(model, load_graspsam(out))


def test_mismatched_or_broken_files_give_clear_errors(tmp_path: Path) -> None:
    model = build_graspsam("graspsam_tiny_rein")
    out = save_graspsam(model, tmp_path / "run")

    with pytest.raises(CheckpointError, match="not found"):
        load_graspsam(tmp_path / "missing.safetensors")
    with pytest.raises(CheckpointError, match=r"holds no model\.safetensors"):
        load_graspsam(tmp_path)

    # Weights of another configuration under this config: missing/unexpected keys are named.
    other = save_graspsam(build_graspsam("graspsam_tiny_lora"), tmp_path / "lora")
    (out / WEIGHTS_NAME).write_bytes((other / WEIGHTS_NAME).read_bytes())
    with pytest.raises(CheckpointError, match=r"missing keys \['adapter.reins"):
        load_graspsam(out)

    # A tensor with the wrong shape.
    save_graspsam(model, tmp_path / "shape")
    tensors = load_file(str(tmp_path / "shape" / WEIGHTS_NAME))
    tensors["decoder.hf_token.weight"] = torch.zeros(2, 256)
    save_file(tensors, str(tmp_path / "shape" / WEIGHTS_NAME))
    with pytest.raises(CheckpointError, match=r"'decoder\.hf_token\.weight' has shape"):
        load_graspsam(tmp_path / "shape")

    # Not a GraspSAM file at all, and a corrupt one.
    save_file({"x": torch.zeros(1)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(CheckpointError, match="no GraspSAM config"):
        load_graspsam(tmp_path / "plain.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_graspsam(tmp_path / "junk.safetensors")

    # A config from the future / with unknown fields.
    header = json.loads((out / CONFIG_NAME).read_text())
    (out / CONFIG_NAME).write_text(json.dumps({**header, "format_version": 99}))
    with pytest.raises(CheckpointError, match="format_version 99"):
        load_graspsam(out)
    header["config"]["bogus"] = 1
    (out / CONFIG_NAME).write_text(json.dumps(header))
    with pytest.raises(CheckpointError, match="unknown GraspSAMConfig key"):
        load_graspsam(out)


def test_recorded_sam_source_is_the_default(tmp_path: Path) -> None:
    donor = perturbed(build_graspsam("graspsam_tiny_none", seed=4), seed=0)
    sam_file = write_sam_checkpoint(donor, tmp_path / "official.pt")
    model = perturbed(build_graspsam("graspsam_tiny_none", sam_checkpoint=sam_file), seed=9)
    assert torch.equal(next(model.sam.parameters()), next(donor.sam.parameters()))
    out = save_graspsam(model, tmp_path / "run")
    assert json.loads((out / CONFIG_NAME).read_text())["sam_source"] == str(sam_file)
    assert_same_outputs(model, load_graspsam(out))  # rebuilt from the recorded file
    sam_file.unlink()
    with pytest.raises(CheckpointError, match="does not exist here"):
        load_graspsam(out)


def test_files_with_removed_options_load_when_off_and_are_refused_when_on(tmp_path: Path) -> None:
    """Checkpoints of earlier versions (the bundled one too) carry removed decoder and zoom keys."""
    model = perturbed(build_graspsam("graspsam_tiny_rein", backbone="mobile_sam_tiny"), seed=1)
    out = save_graspsam(model, tmp_path / "export", self_contained=True)
    header = json.loads((out / CONFIG_NAME).read_text())
    off = {"early_strides": [16], "angle_bins": 0, "angle_quality": False, "mask_shape": False,
           "zoom": 0.0, "zoom_min_side": 64}
    (out / CONFIG_NAME).write_text(json.dumps({**header, "config": {**header["config"], **off}}))
    loaded = load_graspsam(out)
    assert loaded.config == model.config
    assert_same_outputs(model, loaded)
    for key, value in {"early_strides": [16, 4], "angle_bins": 18, "mask_shape": True, "zoom": 3.3}.items():
        (out / CONFIG_NAME).write_text(json.dumps({**header, "config": {**header["config"], key: value}}))
        with pytest.raises(CheckpointError, match=rf"bad config: .*'{key}' is .*option was removed"):
            load_graspsam(out)
