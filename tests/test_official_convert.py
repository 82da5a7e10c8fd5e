"""``graspsam convert``: a checkpoint in the official training code's key layout -> a GraspSAM model.

The checkpoints are made here from the official model's state-dict key names and shapes
(``fixtures/official_graspsam_keys.json``) with random values, laid out as the official ``train.py``
saves them: the aliases hold the same tensors as what they alias, and the frozen parts the file holds
(prompt encoder, SAM decoder) are those of the SAM checkpoint the model was built from.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from graspsam.apps.cli import main
from graspsam.modeling.official import convert_official_checkpoint
from graspsam.modeling.registry import build_graspsam
from graspsam.modeling.serialization import load_graspsam
from graspsam.modeling.weights import CheckpointError

KEYS = json.loads((Path(__file__).parent / "fixtures" / "official_graspsam_keys.json").read_text())
VARIANTS = {"vit_t_w_ad": "mobile_sam", "eff_vit_t_w_ad": "efficient_sam_vitt"}
ALIASES = ("transformer.", "iou_token.", "mask_tokens.", "iou_prediction_head.", "output_upscaling.",
           "output_hypernetworks_mlps.")


NEW_PARTS = ("hf_token", "hf_mlp", "grasp_token", "grasp_mlp", "compress_vit_feat", "compress_vit_feat_g",
             "embedding_encoder_mask", "embedding_maskfeature", "embedding_encoder_grasp",
             "embedding_graspfeature")


def _sam_file(backbone: str, folder: Path) -> tuple[Path, dict[str, torch.Tensor]]:
    """A random 'official SAM checkpoint' (our SAM's keys are the official file's, key for key)."""
    sam = build_graspsam(f"graspsam_{backbone}_rein", seed=3).sam.state_dict()
    path = folder / f"{backbone}_sam.pt"
    torch.save({"model": sam} if backbone.startswith("efficient") else sam, path)
    return path, sam


def official_checkpoint(variant: str, sam: dict[str, torch.Tensor], seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state: dict[str, torch.Tensor] = {}
    for key, shape in KEYS[variant].items():
        if key.startswith("encoder.prompt_encoder."):
            state[key] = sam[key.removeprefix("encoder.")].clone()
        elif key.startswith("decoder.mask_decoder."):
            state[key] = sam[key.removeprefix("decoder.")].clone()
        else:
            state[key] = torch.randn(shape, generator=g)
    for key in state:  # aliases: the same tensors, registered twice
        if key.startswith("encoder.image_encoder."):
            state[key] = state[key.removeprefix("encoder.")]
        elif key.startswith("decoder.") and key.removeprefix("decoder.").startswith(ALIASES):
            state[key] = state["decoder.mask_decoder." + key.removeprefix("decoder.")]
    return state


def _save(state: dict[str, torch.Tensor], path: Path) -> Path:
    torch.save({"epoch": 3, "model": state, "optimizer": {"state": {}, "param_groups": []}, "scheduler": {}},
               path)
    return path


@pytest.mark.parametrize("variant", ["vit_t_w_ad", "eff_vit_t_w_ad"])
def test_official_checkpoint_converts_tensor_for_tensor(variant: str, tmp_path: Path) -> None:
    backbone = VARIANTS[variant]
    sam_path, sam = _sam_file(backbone, tmp_path)
    state = official_checkpoint(variant, sam)
    ckpt = _save(state, tmp_path / "epoch_03.pth")
    out = tmp_path / "converted"
    assert main(["convert", str(ckpt), "--out", str(out), "--sam-checkpoint", str(sam_path),
                 "--json", str(tmp_path / "report.json")]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["model"] == f"graspsam_{backbone}_rein"
    # Dropped: every alias and only the layers the official forward never uses.
    for key in report["dropped"]:
        unused = ".transform." in key or ".merge." in key
        assert key.startswith(("encoder.image_encoder.", "decoder.")) or unused
    assert any(".merge." in k for k in report["dropped"])
    assert "decoder.grasp_header.fusion.weight" in report["dropped"]

    model = load_graspsam(out, sam_checkpoint=sam_path)
    ours = model.state_dict()
    header = {"point_predictor": "quality", "width_predictor": "width", "cos_predictor": "angle_cos",
              "sin_predictor": "angle_sin"}
    checked = 0
    for key, value in state.items():
        if key.startswith("image_encoder.reins.") and ".transform." not in key and ".merge." not in key:
            rest = key.removeprefix("image_encoder.reins.")
            target = "adapter.reins." + (rest if backbone == "mobile_sam" else f"0.{rest}")
        elif key.startswith("decoder.grasp_header.") and "fusion" not in key:
            part, _, rest = key.removeprefix("decoder.grasp_header.").partition(".")
            target = f"decoder.grasp_header.{header[part]}.{rest}"
        elif key.startswith("decoder.") and key.split(".")[1] in NEW_PARTS:
            target = key
        elif key.startswith("decoder.mask_decoder."):
            target = "sam." + key.removeprefix("decoder.")
        else:
            continue
        assert torch.equal(ours[target], value), key
        checked += 1
    # Every tensor of ours outside the frozen SAM was checked against the file (none left at random init).
    assert checked == len([k for k in ours if not k.startswith("sam.")]) + len(
        [k for k in state if k.startswith("decoder.mask_decoder.")])


def test_unknown_missing_and_foreign_sam_keys_are_named(tmp_path: Path, capsys) -> None:
    sam_path, sam = _sam_file("mobile_sam", tmp_path)
    state = official_checkpoint("vit_t_w_ad", sam)

    extra = dict(state, **{"decoder.depth_head.weight": torch.zeros(3)})
    with pytest.raises(CheckpointError, match=r"1 unknown key\(s\) \['decoder.depth_head.weight'\]"):
        convert_official_checkpoint(_save(extra, tmp_path / "a.pth"), tmp_path / "a",
                                    sam_checkpoint=sam_path)

    lacking = {k: v for k, v in state.items() if k != "decoder.hf_token.weight"}
    with pytest.raises(CheckpointError, match=r"1 missing key\(s\) \['decoder.hf_token.weight'\]"):
        convert_official_checkpoint(_save(lacking, tmp_path / "b.pth"), tmp_path / "b",
                                    sam_checkpoint=sam_path)

    other_sam = tmp_path / "other_sam.pt"
    torch.save(build_graspsam("graspsam_mobile_sam_rein", seed=4).sam.state_dict(), other_sam)
    with pytest.raises(CheckpointError, match="trained with another SAM"):
        convert_official_checkpoint(_save(state, tmp_path / "c.pth"), tmp_path / "c",
                                    sam_checkpoint=other_sam)

    # From the command line: exit 2 with the reason, nothing written.
    args = ["convert", str(tmp_path / "b.pth"), str(tmp_path / "d"), "--sam-checkpoint", str(sam_path)]
    assert main(args) == 2
    assert "decoder.hf_token.weight" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_files_that_need_code_are_refused(tmp_path: Path, capsys) -> None:
    import argparse

    # A pickle that imports a class (how a pickle runs code): torch.load(weights_only=True) refuses it.
    path = tmp_path / "evil.pth"
    torch.save({"model": {"x": torch.zeros(1)}, "args": argparse.Namespace(lr=1e-5)}, path)
    assert main(["convert", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "not a plain tensor checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_side_by_side_without_the_official_code_says_how_to_get_it(tmp_path: Path) -> None:
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "official_side_by_side.py"
    for extra in ([], ["--official", str(tmp_path)]):
        proc = subprocess.run([sys.executable, str(script), *extra], capture_output=True, text=True,
                              timeout=60)
        assert proc.returncode == 2
        assert "git clone https://github.com/gist-ailab/GraspSAM" in proc.stdout
    assert "is not a checkout of the official GraspSAM code" in proc.stdout
