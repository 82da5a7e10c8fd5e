"""ONNX export (``graspsam.export``, ``graspsam export``): the graphs compute what the PyTorch model
computes, for both SAM families and every prompt kind, and an export folder is a model like any other."""

from __future__ import annotations

import json
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

pytest.importorskip("onnxruntime", reason="the export extra (onnxruntime) is not installed")
pytest.importorskip("onnxscript", reason="the export extra (onnxscript) is not installed")

from graspsam.apps.cli import main
from graspsam.export import MANIFEST_NAME, ExportError, OnnxGraspModel, export_onnx, is_onnx_export
from graspsam.inference.loading import load_model
from graspsam.inference.predictor import GraspPredictor
from graspsam.modeling.graspsam import OUTPUT_FIELDS
from graspsam.modeling.registry import build_graspsam

# float32 through two runtimes: the graphs are checked at export to 1e-4 (DEFAULT_ATOL).
ATOL = 1e-4


@pytest.fixture(scope="module")
def bundled_export(tmp_path_factory) -> Path:
    """The bundled model (MobileSAM family: SAM's padding point and dense no-mask prompt)."""
    out = tmp_path_factory.mktemp("onnx_default")
    export_onnx(load_model("graspsam_default"), out, source="graspsam_default")
    return out


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory) -> tuple[Path, Path]:
    """A random tiny EfficientSAM-family model, exported through the CLI (the command's test too)."""
    out = tmp_path_factory.mktemp("onnx_tiny")
    report = out.parent / "tiny_manifest.json"
    assert main(["export", "graspsam_tiny_rein", "--out", str(out), "--json", str(report)]) == 0
    return out, report


@pytest.fixture(scope="module")
def scene() -> np.ndarray:
    return np.asarray(Image.open(files("graspsam") / "assets/example_scene.png").convert("RGB"))


def _prompt_cases(s: int) -> list[dict]:
    g = torch.Generator().manual_seed(3)
    coords = torch.rand(1, 3, 4, 2, generator=g) * s
    labels = torch.tensor([[[1, 0, -1, -1], [1, 1, 1, 0], [1, -1, -1, -1]]])
    boxes = torch.tensor(
        [[[4.0, 6.0, s * 0.5, s * 0.6], [0.0, 0.0, s - 1.0, s - 1.0], [s * 0.3, s * 0.2, s * 0.9, s * 0.8]]]
    )
    return [
        {"point_coords": coords, "point_labels": labels},
        {"boxes": boxes},
        {"point_coords": coords, "point_labels": labels, "boxes": boxes},
        {"point_coords": coords[:, :1, :1], "point_labels": labels[:, :1, :1]},  # P = 1, N = 1
    ]


def test_manifest_records_files_and_the_measured_difference(bundled_export: Path) -> None:
    manifest = json.loads((bundled_export / MANIFEST_NAME).read_text())
    assert manifest["format"] == "graspsam-onnx" and manifest["family"] == "mobile_sam"
    assert manifest["img_size"] == 256 and manifest["config"]["backbone"] == "mobile_sam_sim"
    assert isinstance(manifest["opset"], int) and manifest["opset"] >= 17
    for entry in manifest["files"].values():
        assert (bundled_export / entry["path"]).stat().st_size == entry["bytes"]
    diffs = manifest["verified"]["max_abs_diff"]
    assert set(diffs) == {f"encoder.{k}" for k in ("embedding", "mask_features", "grasp_features")} | {
        f"decoder.{k}" for k in OUTPUT_FIELDS
    }
    assert all(0 <= v <= ATOL for v in diffs.values()), diffs
    assert is_onnx_export(bundled_export) and is_onnx_export(bundled_export / MANIFEST_NAME)


@pytest.mark.parametrize("which", ["bundled", "tiny"])
def test_onnx_model_matches_pytorch_for_every_prompt_kind(which, request) -> None:
    # Random models come from the registry's seeded weights, the same as the exported ones.
    if which == "bundled":
        folder, torch_model = request.getfixturevalue("bundled_export"), load_model("graspsam_default")
    else:
        folder, torch_model = request.getfixturevalue("tiny_export")[0], build_graspsam("graspsam_tiny_rein")
    torch_model.eval()
    onnx_model = OnnxGraspModel(folder)
    s = onnx_model.img_size
    assert s == torch_model.img_size and onnx_model.family == torch_model.family
    image = torch.randn(2, 3, s, s, generator=torch.Generator().manual_seed(1))  # two images: a loop
    with torch.no_grad():
        ref_feats = torch_model.encode_image(image)
        feats = onnx_model.encode_image(image)
        for name in ("embedding", "mask_features", "grasp_features"):
            np.testing.assert_allclose(getattr(feats, name), getattr(ref_feats, name), atol=ATOL, rtol=0)
        cases = [{k: v.expand(2, *v.shape[1:]) for k, v in c.items()} for c in _prompt_cases(s)]
        for case in cases:
            ref = torch_model.decode(ref_feats, **case)
            got = onnx_model.decode(feats, **case)
            for k in OUTPUT_FIELDS:
                assert getattr(got, k).shape == getattr(ref, k).shape
                np.testing.assert_allclose(getattr(got, k), getattr(ref, k), atol=ATOL, rtol=0, err_msg=k)
    # The prompts matter (a graph that ignored them would pass the checks above only by accident).
    first, second = (onnx_model.decode(feats, **c).mask for c in cases[:2])
    assert (first - second).abs().max() > 1e-2


def test_predictor_on_the_export_gives_the_pytorch_grasps(bundled_export: Path, scene: np.ndarray) -> None:
    torch_predictor = GraspPredictor.from_pretrained("graspsam_default")
    onnx_predictor = GraspPredictor.from_pretrained(bundled_export)
    assert isinstance(onnx_predictor.model, OnnxGraspModel)
    torch_predictor.set_image(scene)
    onnx_predictor.set_image(scene)
    for prompt in ({"point_coords": [[120, 140]], "point_labels": [1]}, {"box": [60, 60, 200, 220]}):
        a = torch_predictor.predict(top_k=5, **prompt)
        b = onnx_predictor.predict(top_k=5, **prompt)
        assert len(a.grasps) > 0 and len(a.grasps) == len(b.grasps)
        np.testing.assert_allclose(b.grasps.center, a.grasps.center, atol=1e-3)
        np.testing.assert_allclose(b.grasps.angle, a.grasps.angle, atol=1e-3)
        np.testing.assert_allclose(b.grasps.width, a.grasps.width, atol=1e-2)
        np.testing.assert_allclose(b.maps["quality"], a.maps["quality"], atol=ATOL)
        assert (a.mask != b.mask).sum() <= 0.001 * a.mask.size  # logits within 1e-4 of the threshold


def test_cli_export_and_predict_on_the_folder(tiny_export, bundled_export: Path, tmp_path: Path) -> None:
    folder, report = tiny_export
    manifest = json.loads(report.read_text())
    assert manifest == json.loads((folder / MANIFEST_NAME).read_text())
    assert manifest["family"] == "efficient_sam" and manifest["name"] == "graspsam_tiny_rein"
    image = tmp_path / "scene.png"
    Image.open(files("graspsam") / "assets/example_scene.png").save(image)
    outs = {}
    for name, model in (("onnx", str(bundled_export)), ("torch", "graspsam_default")):
        out = tmp_path / name
        assert main(["predict", str(image), "--point", "120,140", "--model", model, "--out", str(out)]) == 0
        outs[name] = json.loads(next(out.glob("*.json")).read_text())
    ga, gb = (outs[k]["results"][0]["grasps"] for k in ("torch", "onnx"))
    assert len(ga) == len(gb) > 0
    np.testing.assert_allclose([g["center"] for g in gb], [g["center"] for g in ga], atol=1e-3)
    np.testing.assert_allclose([g["angle"] for g in gb], [g["angle"] for g in ga], atol=1e-3)
    assert outs["onnx"]["model"] == str(bundled_export)


def test_export_refuses_a_result_beyond_the_tolerance(tmp_path: Path) -> None:
    out = tmp_path / "strict"
    out.mkdir()
    (out / MANIFEST_NAME).write_text("{}")  # a stale manifest must not survive a failed export
    with pytest.raises(ExportError, match="differ from PyTorch"):
        export_onnx(build_graspsam("graspsam_tiny_none"), out, atol=0.0)
    assert not (out / MANIFEST_NAME).exists()
    with pytest.raises(ExportError, match="not a GraspSAM ONNX export"):
        OnnxGraspModel(out)


def _copy_export(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def test_broken_export_folders_are_refused_with_the_reason(tiny_export, tmp_path: Path) -> None:
    folder = tiny_export[0]
    corrupt = _copy_export(folder, tmp_path / "corrupt")
    data = bytearray((corrupt / "decoder.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (corrupt / "decoder.onnx").write_bytes(bytes(data))
    with pytest.raises(ExportError, match="SHA-256"):
        OnnxGraspModel(corrupt)

    missing = _copy_export(folder, tmp_path / "missing")
    (missing / "encoder.onnx").unlink()
    with pytest.raises(ExportError, match=r"encoder\.onnx, which is missing"):
        load_model(missing)

    for name, text, message in (
        ("badjson", "{not json", "not readable JSON"),
        ("otherformat", json.dumps({"format": "something-else"}), "not a 'graspsam-onnx' manifest"),
        ("newer", json.dumps({"format": "graspsam-onnx", "format_version": 99}), "format_version 99"),
        ("partial", json.dumps({"format": "graspsam-onnx", "format_version": 1}), "incomplete or malformed"),
    ):
        bad = _copy_export(folder, tmp_path / name)
        (bad / MANIFEST_NAME).write_text(text)
        with pytest.raises(ExportError, match=message):
            OnnxGraspModel(bad)


def test_onnx_model_refuses_what_it_cannot_do(tiny_export) -> None:
    folder = tiny_export[0]
    model = load_model(folder)
    s = model.img_size
    with pytest.raises(ValueError, match=r"images must be \[B, 3"):
        model.encode_image(torch.zeros(1, 3, s + 1, s))
    feats = model.encode_image(torch.zeros(1, 3, s, s))
    with pytest.raises(ValueError, match="a prompt is required"):
        model.decode(feats)
    with pytest.raises(ValueError, match="point_labels must be 1"):
        model.decode(feats, point_coords=torch.zeros(1, 1, 1, 2), point_labels=torch.tensor([[[5]]]))
    with pytest.raises(ValueError, match="not on a torch device"):
        model.to("cuda")
    with pytest.raises(ValueError, match="float32"):
        model.to(torch.bfloat16)
    with pytest.raises(ValueError, match="float32 only"):
        GraspPredictor(model, precision="bfloat16")
    with pytest.raises(ValueError, match="takes no sam_checkpoint"):
        load_model(folder, sam_checkpoint="sam.safetensors")


def test_cli_export_errors_are_usage_errors(bundled_export: Path, tmp_path: Path, capsys) -> None:
    assert main(["export", "no_such_model", "--out", str(tmp_path / "x")]) == 2
    assert "unknown model 'no_such_model'" in capsys.readouterr().err
    assert main(["export", str(bundled_export), "--out", str(tmp_path / "y")]) == 2
    assert "already an ONNX export" in capsys.readouterr().err
    a_file = tmp_path / "file"
    a_file.write_text("")
    assert main(["export", "graspsam_tiny_rein", "--out", str(a_file)]) == 2
    assert "not a folder" in capsys.readouterr().err


def _self_labelled_jacquard(root: Path, scene: np.ndarray) -> None:
    """The example scene as a Jacquard folder labelled by the PyTorch model's own mask and top grasp
    per object (2 Base, 2 New), so the PyTorch model scores ~1 and the export must match it."""
    meta = json.loads((files("graspsam") / "assets/example_scene.json").read_text())
    predictor = GraspPredictor.from_pretrained("graspsam_default")
    predictor.set_image(scene)
    keys = []
    for i, obj in enumerate(meta["objects"]):
        result = predictor.predict(box=obj["box"], top_k=1)
        assert len(result.grasps) == 1 and result.mask.any()
        name = f"{i:04x}obj"
        (root / name).mkdir(parents=True)
        Image.fromarray(scene).save(root / name / f"0_{name}_RGB.png")
        Image.fromarray(result.mask.astype(np.uint8) * 255).save(root / name / f"0_{name}_mask.png")
        (root / name / f"0_{name}_grasps.txt").write_text(result.grasps.to_jacquard_text())
        keys.append(f"0_{name}")
    (root / "splits").mkdir()
    (root / "splits" / "seen.txt").write_text("\n".join(keys[:2]) + "\n")
    (root / "splits" / "unseen.txt").write_text("\n".join(keys[2:]) + "\n")


def test_eval_on_the_export_scores_what_the_pytorch_model_scores(
    bundled_export: Path, scene: np.ndarray, tmp_path: Path
) -> None:
    root = tmp_path / "jacquard"
    _self_labelled_jacquard(root, scene)
    reports = {}
    for name, model in (("torch", "graspsam"), ("onnx", str(bundled_export))):  # graspsam: the bundled
        out = tmp_path / f"{name}.json"
        argv = ["eval", "--model", model, "--data", f"jacquard:{root}", "--prompt", "box", "--seed", "0",
                "--json", str(out), "--quiet"]
        assert main(argv) == 0
        reports[name] = json.loads(out.read_text())["results"][0]
    a, b = reports["torch"], reports["onnx"]
    # Base is the test part of the seen keys (here 1 of 2); New is every unseen key.
    assert a["samples"] == b["samples"] and a["samples"]["new"] == 2 and a["samples"]["base"] >= 1
    successes = a["per_sample"]["base"]["success"]["1"] + a["per_sample"]["new"]["success"]["1"]
    assert sum(successes) >= len(successes) - 1  # the labels are the PyTorch model's own grasps
    for split in ("base", "new"):
        got, want = b["per_sample"][split], a["per_sample"][split]
        assert got["success"] == want["success"]
        np.testing.assert_allclose(got["mask_iou"], want["mask_iou"], atol=1e-3)
    assert b["h"] == a["h"]
