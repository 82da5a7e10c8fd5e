"""``graspsam predict`` / ``demo`` / ``benchmark`` / ``serve`` from the command line (in-process)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import graspsam
from graspsam.apps.cli import main


@pytest.fixture()
def scene(tmp_path: Path) -> tuple[Path, Path]:
    img = np.random.default_rng(0).integers(0, 256, (60, 80, 3), dtype=np.uint8)
    Image.fromarray(img).save(tmp_path / "scene.png")
    Image.fromarray(np.full((60, 80), 650, np.uint16)).save(tmp_path / "depth.png")  # millimetres
    return tmp_path / "scene.png", tmp_path / "depth.png"


def test_predict_points_and_boxes_with_poses(scene: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    image, depth = scene
    out = tmp_path / "out"
    code = main(
        [
            "predict",
            str(image),
            "--model",
            "graspsam_tiny_rein",
            "--point",
            "30,20",
            "--neg-point",
            "5,5",
            "--box",
            "10,10,50,40",
            "--box",
            "40,20,79,59",
            "--top-k",
            "2",
            "--depth",
            str(depth),
            "--intrinsics",
            "100,100,39.5,29.5",
            "--out",
            str(out),
            "--json",
            str(tmp_path / "r.json"),
        ]
    )
    assert code == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report == json.loads((out / "scene_grasps.json").read_text())
    kinds = [r["prompt"]["kind"] for r in report["results"]]
    assert kinds == ["points", "box", "box"]  # two boxes: points stay their own prompt
    assert report["results"][0]["prompt"]["point_labels"] == [1, 0]
    for r in report["results"]:
        assert len(r["poses"]) == len(r["grasps"])
        for p in r["poses"]:
            assert p["valid"] and p["position"][2] == pytest.approx(0.65)  # uint16 -> 0.001 m default
    overlay = np.asarray(Image.open(out / "scene_grasps.png"))
    assert overlay.shape == (60, 80, 3)
    assert "prompt 0 (points)" in capsys.readouterr().out


def test_predict_reranks_with_an_outcome_model(scene: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    from graspsam.modeling.grasp_outcome import GraspOutcomeConfig, GraspOutcomeNet, save_grasp_outcome

    image, depth = scene
    small = GraspOutcomeNet(GraspOutcomeConfig(cells=16, width=4))
    model = save_grasp_outcome(small, tmp_path / "o.safetensors")
    base = ["predict", str(image), "--model", "graspsam_tiny_rein", "--box", "10,10,50,40", "--top-k", "3",
            "--depth", str(depth), "--intrinsics", "100,100,39.5,29.5", "--out", str(tmp_path)]
    assert main([*base, "--rerank", str(model), "--json", str(tmp_path / "r.json")]) == 0
    grasps = json.loads((tmp_path / "r.json").read_text())["results"][0]["grasps"]
    quality = [g["quality"] for g in grasps]
    assert len(grasps) == 3 and all(0.0 <= q <= 1.0 for q in quality) and quality == sorted(quality)[::-1]
    assert main([*base, "--json", str(tmp_path / "plain.json")]) == 0
    plain = json.loads((tmp_path / "plain.json").read_text())["results"][0]["grasps"]
    assert [g["center"] for g in plain] != [g["center"] for g in grasps]
    assert main([*base, "--rerank", str(tmp_path / "missing.safetensors")]) == 2
    assert "grasp-outcome model not found" in capsys.readouterr().err


def test_predict_mixed_prompt_and_stdout_json(scene: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    image, _ = scene
    code = main(
        [
            "predict",
            str(image),
            "--model",
            "graspsam_tiny_rein",
            "--point",
            "30,20",
            "--box",
            "10,10,50,40",
            "--out",
            str(tmp_path),
            "--json",
            "-",
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    report = json.loads(text[text.index("{") : text.rindex("}") + 1])
    assert [r["prompt"]["kind"] for r in report["results"]] == ["mixed"]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ([], "no prompt"),
        (["--point", "3"], "expected 2"),
        (["--point", "a,b"], "expected 2"),
        (["--box", "1,2,3"], "expected 4"),
        (["--point", "500,5"], "outside the 80x60 image"),
        (["--neg-point", "5,5"], "foreground point"),
        (["--point", "5,5", "--top-k", "0"], "--top-k"),
        (["--point", "5,5", "--depth", "d.png"], "go together"),
        (["--point", "5,5", "--rerank"], "--rerank needs --depth"),
        (["--point", "5,5", "--model", "graspsam_nope"], "unknown model 'graspsam_nope'"),
        (["--point", "5,5", "--model", "no/such/ckpt"], "does not exist"),
        (["--point", "5,5", "--zoom", "0.5"], "zoom must be 0 (off) or >= 1"),
        (["--point", "5,5", "--zoom", "2", "--zoom-max-side", "2"], "zoom_max_side must be a fraction"),
        (["--point", "5,5", "--zoom-max-side", "0.2"], "give zoom=k"),
    ],
)
def test_predict_usage_errors(
    scene: tuple[Path, Path], tmp_path: Path, capsys, extra: list[str], message: str
) -> None:
    image, _ = scene
    args = ["predict", str(image), "--out", str(tmp_path)]
    if "--model" not in extra:
        args += ["--model", "graspsam_tiny_rein"]
    assert main(args + extra) == 2
    assert message in capsys.readouterr().err


def test_predict_bad_image_files(tmp_path: Path, capsys) -> None:
    (tmp_path / "notes.png").write_text("not an image")
    assert (
        main(["predict", str(tmp_path / "notes.png"), "--point", "1,1", "--model", "graspsam_tiny_rein"]) == 2
    )
    assert "not a readable image" in capsys.readouterr().err
    Image.fromarray(np.zeros((8, 8, 4), np.uint8)).save(tmp_path / "rgba.png")
    assert (
        main(["predict", str(tmp_path / "rgba.png"), "--point", "1,1", "--model", "graspsam_tiny_rein"]) == 2
    )
    assert "transparency" in capsys.readouterr().err
    Image.fromarray(np.zeros((8, 8), np.uint16)).save(tmp_path / "depth16.png")
    tiny = ["--point", "1,1", "--model", "graspsam_tiny_rein"]
    assert main(["predict", str(tmp_path / "depth16.png"), *tiny]) == 2
    assert "mode 'I;16' (1 channel)" in capsys.readouterr().err
    # A decompression bomb: a small PNG declaring 100 M pixels is refused before it is decoded.
    Image.new("1", (10000, 10000)).save(tmp_path / "bomb.png")
    assert main(["predict", str(tmp_path / "bomb.png"), *tiny]) == 2
    err = capsys.readouterr().err
    assert "bomb.png is 10000x10000 pixels; the limit is" in err and "Traceback" not in err
    Image.new("1", (20000, 20000)).save(tmp_path / "bomb2.png")  # over PIL's own limit too
    assert main(["predict", str(tmp_path / "bomb2.png"), *tiny]) == 2
    assert "bomb2.png declares too many pixels" in capsys.readouterr().err
    assert main(["predict", str(tmp_path / "missing.png"), "--point", "1,1"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_demo(tmp_path: Path, capsys) -> None:
    from graspsam.modeling.registry import bundled_model_path

    if bundled_model_path("graspsam_default") is None:
        assert main(["demo", "--out", str(tmp_path / "d0")]) == 2
        assert "bundled model 'graspsam_default' is missing" in capsys.readouterr().err
    assert (
        main(
            [
                "demo",
                "--out",
                str(tmp_path / "d"),
                "--model",
                "graspsam_tiny_rein",
                "--json",
                str(tmp_path / "d.json"),
            ]
        )
        == 0
    )
    report = json.loads((tmp_path / "d.json").read_text())
    example = json.loads((Path(graspsam.__file__).parent / "assets" / "example_scene.json").read_text())
    names = [o["name"] for o in example["objects"]]
    assert len(report["results"]) == 2 * len(names)  # each object: a point and a box prompt
    assert sorted(r["object"] for r in report["results"]) == sorted(names * 2)
    for name in ("demo_points.png", "demo_boxes.png", "demo.json"):
        assert (tmp_path / "d" / name).is_file()
    assert report["reranked_by"] is None


def test_demo_reranks_on_the_example_depth(tmp_path: Path, capsys) -> None:
    from graspsam.inference.results import rle_to_mask

    args = ["demo", "--out", str(tmp_path / "d"), "--model", "graspsam_tiny_rein",
            "--json", str(tmp_path / "r.json")]
    assert main([*args, "--rerank"]) == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["reranked_by"] == "grasp_outcome_default"
    for item in report["results"]:
        quality = [g["quality"] for g in item["grasps"]]
        assert len(quality) == 3 and quality == sorted(quality, reverse=True)
        mask = rle_to_mask(item["mask"])
        if mask.any():  # reranked grasps are centred on the (depth-cut) mask they were placed on
            assert mask[int(item["grasps"][0]["center"][1]), int(item["grasps"][0]["center"][0])]
    assert main([*args, "--rerank", str(tmp_path / "missing.safetensors")]) == 2
    assert "missing.safetensors" in capsys.readouterr().err


def test_benchmark_tiny(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    assert (
        main(
            [
                "benchmark",
                "--backbone",
                "tiny",
                "--image-size",
                "96",
                "--prompts",
                "3",
                "--points",
                "2",
                "--repeats",
                "1",
                "--warmup",
                "0",
                "--precision",
                "float32",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    report = json.loads(out.read_text())
    t = report["results"]["tiny_rein"]["float32"]
    assert t["encode_ms"] > 0 and set(t["end_to_end_ms"]) == {"1", "3"}
    # The optimised float32 path reproduces the plain one (issue 7: within 1e-4).
    same = report["results"]["tiny_rein"]["float32_vs_plain"]
    assert same["max_abs_diff_quality"] < 1e-4 and same["mask_iou"] > 0.99
    assert t["decode_ms_per_prompt"]["1"] > 0 and t["postprocess_ms_per_prompt"]["3"] > 0
    assert report["threads"] == 2 and report["image_size"] == 96
    # Only this machine's figures: no ratio to numbers measured elsewhere.
    assert not any("official" in key for key in report["results"]["tiny_rein"])


def test_benchmark_refuses_emulated_bfloat16(tmp_path: Path, capsys, monkeypatch) -> None:
    from graspsam.modeling import fused_ops

    monkeypatch.setattr(fused_ops, "cpu_bf16_supported", lambda: False)
    small = ["benchmark", "--backbone", "tiny", "--image-size", "64", "--prompts", "2", "--points", "1",
             "--repeats", "1", "--warmup", "0"]
    assert main([*small, "--precision", "bfloat16"]) == 2
    assert "no bfloat16 units" in capsys.readouterr().err
    # Without --precision: float32 only, and it says why bfloat16 is left out.
    out = tmp_path / "bench.json"
    assert main([*small, "--json", str(out)]) == 0
    assert "bfloat16 not timed" in capsys.readouterr().out
    entry = json.loads(out.read_text())["results"]["tiny_rein"]
    assert "float32" in entry and "bfloat16" not in entry


def test_predict_falls_back_from_emulated_bfloat16(scene: tuple[Path, Path], tmp_path: Path,
                                                   monkeypatch) -> None:
    from graspsam.modeling import fused_ops

    monkeypatch.setattr(fused_ops, "cpu_bf16_supported", lambda: False)
    image, _ = scene
    args = ["predict", str(image), "--model", "graspsam_tiny_rein", "--point", "30,20", "--out",
            str(tmp_path / "out"), "--json", str(tmp_path / "r.json")]
    with pytest.warns(RuntimeWarning, match="no bfloat16 units.*running in float32"):
        assert main([*args, "--precision", "bfloat16"]) == 0
    bf = json.loads((tmp_path / "r.json").read_text())
    assert main(args) == 0
    # The fallback is float32 itself: the same grasps as a float32 run.
    assert bf["results"][0]["grasps"] == json.loads((tmp_path / "r.json").read_text())["results"][0]["grasps"]


def test_compare_outputs_bfloat16() -> None:
    import torch

    from graspsam.inference.benchmark import compare_outputs
    from graspsam.inference.predictor import GraspPredictor
    from graspsam.modeling.registry import build_graspsam

    torch.manual_seed(0)
    model = build_graspsam("graspsam_tiny_rein")
    same = compare_outputs(GraspPredictor(model), GraspPredictor(model), image_size=64, points_per_prompt=2)
    assert same["mask_iou"] == 1.0 and same["max_abs_diff_quality"] == 0.0
    bf = compare_outputs(
        GraspPredictor(model), GraspPredictor(model, precision="bfloat16"), image_size=64, points_per_prompt=2
    )
    assert 0.5 < bf["mask_iou"] <= 1.0 and bf["max_abs_diff_quality"] < 0.25


def test_serve_rejects_unknown_model(capsys) -> None:
    assert main(["serve", "--model", "graspsam_nope"]) == 2
    assert "unknown model" in capsys.readouterr().err


def test_predict_text_and_all_objects(scene: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    pytest.importorskip("transformers")
    from inference_standin import tiny_grounding_dino

    model, processor = tiny_grounding_dino()
    gdino = tmp_path / "gdino"
    model.save_pretrained(gdino)
    processor.save_pretrained(gdino)
    image, _ = scene
    base = [
        "predict",
        str(image),
        "--model",
        "graspsam_tiny_rein",
        "--grounding-model",
        str(gdino),
        "--out",
        str(tmp_path),
    ]
    assert (
        main(
            [
                *base,
                "--text",
                "red mug",
                "--all-objects",
                "--box-threshold",
                "0.3",
                "--json",
                str(tmp_path / "t.json"),
            ]
        )
        == 0
    )
    report = json.loads((tmp_path / "t.json").read_text())
    assert report["success"] and len(report["results"]) >= 2  # the text prompt + every object box
    assert report["results"][0]["detection"]["text"] == "red mug."
    # No box for the category-agnostic phrase: reported as a failure, exit code 1.
    assert main([*base, "--all-objects", "--box-threshold", "1.0", "--json", str(tmp_path / "f.json")]) == 1
    failed = json.loads((tmp_path / "f.json").read_text())
    assert failed["success"] is False and "no object detected" in failed["error"]
    assert "failure" in capsys.readouterr().out


def test_predict_with_test_time_augmentation(scene: tuple[Path, Path], tmp_path: Path, capsys,
                                             monkeypatch) -> None:
    from graspsam.inference import predictor as predictor_module

    made = []
    real = predictor_module.GraspPredictor

    def recording(*args, **kwargs):
        made.append(kwargs.get("tta"))
        return real(*args, **kwargs)

    monkeypatch.setattr(predictor_module, "GraspPredictor", recording)
    image, _ = scene
    args = ["predict", str(image), "--model", "graspsam_tiny_rein", "--point", "30,20",
            "--out", str(tmp_path), "--json", "-"]
    assert main([*args, "--tta"]) == 0
    text = capsys.readouterr().out
    report = json.loads(text[text.index("{") : text.rindex("}") + 1])
    assert len(report["results"]) == 1 and made == [True]


def test_image_file_to_rgb_modes() -> None:
    from graspsam.utils.images import image_file_to_rgb

    rgb = np.random.default_rng(1).integers(0, 256, (6, 9, 3), dtype=np.uint8)
    opaque = Image.fromarray(np.dstack([rgb, np.full((6, 9), 255, np.uint8)]), "RGBA")
    np.testing.assert_array_equal(image_file_to_rgb(opaque, "x"), rgb)
    alpha = np.full((6, 9), 255, np.uint8)
    alpha[2, 3] = 254  # one pixel not quite opaque is enough to refuse
    with pytest.raises(ValueError, match=r"x has transparency \(1 of 54 pixels"):
        image_file_to_rgb(Image.fromarray(np.dstack([rgb, alpha]), "RGBA"), "x")
    palette = Image.fromarray(rgb).convert("P")
    np.testing.assert_array_equal(image_file_to_rgb(palette, "x"), np.asarray(palette.convert("RGB")))
    palette.info["transparency"] = int(np.asarray(palette)[0, 0])  # that palette entry is see-through
    with pytest.raises(ValueError, match="transparency"):
        image_file_to_rgb(palette, "x")
    with pytest.raises(ValueError, match=r"mode 'I;16' \(1 channel\)"):
        image_file_to_rgb(Image.fromarray(np.zeros((4, 4), np.uint16)), "x")
    grey = rgb[..., 0]  # 8-bit grey: the channel replicated
    np.testing.assert_array_equal(image_file_to_rgb(Image.fromarray(grey), "x"), np.dstack([grey] * 3))


def test_predict_grey_photo(scene: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    image, _ = scene
    Image.open(image).convert("L").save(tmp_path / "grey.png")
    args = ["predict", str(tmp_path / "grey.png"), "--model", "graspsam_tiny_rein", "--point", "30,20",
            "--out", str(tmp_path), "--json", "-"]
    assert main(args) == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert len(json.loads(text[text.index("{") : text.rindex("}") + 1])["results"]) == 1
