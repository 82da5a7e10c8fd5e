"""``graspsam eval`` / ``graspsam train`` end to end on a generated Jacquard-layout folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from graspsam.apps.cli import main


def _write_jacquard(root: Path, n_seen: int = 10, n_unseen: int = 4, size: int = 96) -> None:
    rng = np.random.default_rng(0)
    seen, unseen = [], []
    for i in range(n_seen + n_unseen):
        obj = f"{i:04x}obj"
        d = root / obj
        d.mkdir(parents=True)
        img = rng.integers(0, 60, (size, size, 3), dtype=np.uint8)
        x, y = (int(v) for v in rng.integers(32, size - 32, 2))
        mask = np.zeros((size, size), np.uint8)
        mask[y - 14 : y + 14, x - 14 : x + 14] = 255
        img[mask > 0] = 200
        Image.fromarray(img).save(d / f"0_{obj}_RGB.png")
        Image.fromarray(mask).save(d / f"0_{obj}_mask.png")
        (d / f"0_{obj}_grasps.txt").write_text(f"{x};{y};20.0;30.0;10.0\r\n{x};{y};-70.0;28.0;10.0\r\n")
        (seen if i < n_seen else unseen).append(f"0_{obj}")
    (root / "splits").mkdir()
    (root / "splits" / "seen.txt").write_text("\n".join(seen) + "\n")
    (root / "splits" / "unseen.txt").write_text("\n".join(unseen) + "\n")


@pytest.fixture(scope="module")
def jacquard(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("jacquard")
    _write_jacquard(root)
    return root


def test_eval_oracle_on_jacquard_layout(jacquard, tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main(
        [
            "eval",
            "--model",
            "oracle",
            "--data",
            f"jacquard:{jacquard}",
            "--prompt",
            "box,3points",
            "--seed",
            "1",
            "--top-k",
            "1,3",
            "--json",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    report = json.loads(out.read_text())
    assert report["base"] == report["new"] == report["h"] == 1.0
    assert report["results"][0]["samples"]["new"] == 4 and report["results"][0]["samples"]["base"] >= 1
    assert len(report["results"]) == 2
    table = capsys.readouterr().out
    assert "oracle (Box)" in table and "oracle (3 points)" in table


def test_eval_rejects_bad_arguments(jacquard):
    assert main(["eval", "--model", "oracle", "--data", str(jacquard)]) == 2
    assert main(["eval", "--model", "oracle", "--data", f"jacquard:{jacquard}", "--prompt", "7points"]) == 2
    assert main(["eval", "--model", "ggcnn", "--data", f"jacquard:{jacquard}"]) == 2  # no weights
    bad = ["eval", "--model", "oracle", "--data", f"jacquard:{jacquard}", "--mask-iou-threshold", "1.5"]
    assert main(bad) == 2


def test_eval_test_set_file(jacquard, tmp_path, capsys):
    held_out = tmp_path / "held_out"
    _write_jacquard(held_out, n_seen=3, n_unseen=2)
    sets = tmp_path / "sets.yaml"
    sets.write_text(
        "test_sets:\n"
        f"  mixed: {{format: jacquard, root: {jacquard}}}\n"
        f"  folders: {{format: jacquard, base: {jacquard}, new: {held_out}}}\n"
    )
    out = tmp_path / "r.json"
    cmd = ["eval", "--model", "oracle", "--data", str(sets), "--data", f"jacquard:{jacquard}"]
    cmd.append("--quiet")
    assert main([*cmd, "--json", str(out)]) == 0
    results = {r["dataset"]: r for r in json.loads(out.read_text())["results"]}
    # One root: every seen key is Base (not only the benchmark's last-10 % Base split), every unseen New.
    assert results["mixed"]["samples"] == {"base": 10, "new": 4}
    # Two folders: each used whole.
    assert results["folders"]["samples"] == {"base": 14, "new": 5}
    # FORMAT:ROOT keeps the benchmark protocol: Base is the last 10 % of the seen keys.
    assert results["jacquard"]["samples"] == {"base": 1, "new": 4}
    header = capsys.readouterr().out.splitlines()[1]
    assert header.index("mixed") < header.index("folders") < header.index("jacquard")

    bad = tmp_path / "bad.yaml"
    for text, message in [
        ("model: x\n", "no 'test_sets' mapping"),
        (f"test_sets: {{one: {{format: jacquard, base: {jacquard}}}}}\n", "needs either 'base' and 'new'"),
        (f"test_sets: {{one: {{format: jacquard, root: {jacquard}, split: x}}}}\n", "unknown keys ['split']"),
        ("test_sets: [\n", "not valid YAML"),
    ]:
        bad.write_text(text)
        assert main(["eval", "--model", "oracle", "--data", str(bad)]) == 2
        assert message in capsys.readouterr().err
    assert main(["eval", "--model", "oracle", "--data", str(tmp_path / "missing.yaml")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["eval", "--model", "oracle", "--data", str(sets), "--splits", "new"]) == 2
    assert "--splits does not apply" in capsys.readouterr().err
    nowhere = tmp_path / "nowhere"
    bad.write_text(f"test_sets: {{one: {{format: jacquard, base: {jacquard}, new: {nowhere}}}}}\n")
    assert main(["eval", "--model", "oracle", "--data", str(bad)]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_train_cli_tiny_graspsam_then_export(jacquard, tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(
        [
            "train",
            f"data.datasets=[jacquard:{jacquard}]",
            "backbone=tiny",
            "adapter=none",
            "epochs=1",
            "batch_size=2",
            f"output_dir={out}",
            "trainer.progress_bar=false",
            "trainer.accelerator=cpu",
            "trainer.loggers=[csv]",
            "model.img_size=128",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    assert (out / "checkpoints" / "last.ckpt" / "model.safetensors").is_file()
    header = json.loads((out / "export" / "config.json").read_text())
    assert header["config"]["adapter"] == "none"
    # The exported run is a model `graspsam eval` can load by path (the GraspSAM detector's loader).
    report = tmp_path / "eval.json"
    rc = main(
        [
            "eval",
            "--model",
            str(out / "export"),
            "--data",
            f"jacquard:{jacquard}",
            "--prompt",
            "box",
            "--max-samples",
            "2",
            "--json",
            str(report),
            "--quiet",
        ]
    )
    assert rc == 0
    r = json.loads(report.read_text())
    assert 0.0 <= r["h"] <= 1.0 and r["results"][0]["samples"] == {"base": 1, "new": 2}
    # --tta goes to the model factory (GraspSAM takes it, the oracle refuses it) and names the row.
    rc = main(["eval", "--model", str(out / "export"), "--data", f"jacquard:{jacquard}", "--prompt", "box",
               "--max-samples", "2", "--tta", "--json", str(report), "--quiet"])
    assert rc == 0 and json.loads(report.read_text())["model"] == f"{out / 'export'} (TTA)"
    capsys.readouterr()
    assert main(["eval", "--model", "oracle", "--data", f"jacquard:{jacquard}", "--tta"]) == 2
    assert "no option(s) tta" in capsys.readouterr().err


def test_eval_rerank_needs_camera_intrinsics_in_the_data(tmp_path, capsys):
    """A folder with depth but without the simulator's camera files (as real Jacquard) cannot be
    reranked: a clear error naming the intrinsics, not a crash."""
    tifffile = pytest.importorskip("tifffile")
    root = tmp_path / "jq"
    _write_jacquard(root, n_seen=2, n_unseen=1)
    for obj in root.iterdir():
        if obj.name != "splits":
            tifffile.imwrite(obj / f"0_{obj.name}_perfect_depth.tiff", np.full((96, 96), 0.6, np.float32))
    base = ["eval", "--model", "oracle", "--data", f"jacquard:{root}", "--depth", "perfect", "--quiet"]
    assert main(base) == 0  # depth alone is fine
    capsys.readouterr()
    assert main([*base, "--rerank"]) == 2
    err = capsys.readouterr().err
    assert "--rerank on --data" in err and "intrinsics=None" in err


def test_eval_splits_all_prints_the_rates(jacquard, tmp_path, capsys):
    out = tmp_path / "all.json"
    rc = main(["eval", "--model", "oracle", "--data", f"jacquard:{jacquard}", "--splits", "all",
               "--prompt", "box", "--json", str(out), "--quiet"])
    assert rc == 0
    table = capsys.readouterr().out
    rate = json.loads(out.read_text())["results"][0]["rates"]["all"]
    header, row = table.splitlines()[2], table.splitlines()[4]
    assert "all" in header and "Base" not in header
    assert row.split()[0] == "oracle" and " - " not in row
    assert f"{float(next(iter(rate.values()))):.2f}" in row


def test_eval_cornell_without_splits_names_the_flag(tmp_path, capsys):
    d = tmp_path / "cornell" / "01"
    d.mkdir(parents=True)
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(d / "pcd0100r.png")
    (d / "pcd0100cpos.txt").write_text("10 20\n30 20\n30 28\n10 28\n")
    rc = main(["eval", "--model", "oracle", "--data", f"cornell:{tmp_path / 'cornell'}", "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "no Base/New lists: use its 'all' split (graspsam eval --splits all)" in err
    assert "split='all'" not in err
    rc = main(["eval", "--model", "oracle", "--data", f"cornell:{tmp_path / 'cornell'}", "--splits", "all",
               "--prompt", "box", "--quiet"])
    assert rc == 0 and "1.00" in capsys.readouterr().out


def test_eval_zoom_reaches_the_predictor(jacquard, tmp_path, monkeypatch, capsys):
    """``--zoom K`` reaches the GraspSAM detector's predictor (which refines each prompt on the object
    crop), the report names the setting, and a K below 1 is a usage error."""
    from graspsam.inference import detector_registry as detector_module
    from graspsam.inference import graspsam_detector

    built = []

    def spy(*args, **kwargs):
        det = graspsam_detector.build_graspsam_detector(*args, **kwargs)
        pred = det.predictor
        built.append((pred.zoom, pred.zoom_min_side, pred.zoom_max_side))
        return det

    monkeypatch.setitem(detector_module._DETECTORS, "graspsam", spy)
    reports = []
    for extra in ([], ["--zoom", "2.5"], ["--zoom", "2.5", "--zoom-max-side", "0.2"],
                  ["--zoom", "2.5", "--zoom-min-side", "40"]):
        out = tmp_path / f"r{len(reports)}.json"
        assert main(["eval", "--model", "graspsam", "--data", f"jacquard:{jacquard}", "--prompt", "box",
                     "--splits", "all", "--json", str(out), "--quiet", *extra]) == 0
        reports.append(json.loads(out.read_text()))
    assert [(z, mx) for z, _, mx in built] == [(0.0, None), (2.5, None), (2.5, 0.2), (2.5, None)]
    assert built[3][1] == 40 and built[1][1] == 64  # the smallest crop: as given, else the predictor's
    assert reports[1]["results"][0]["model"] == "graspsam (zoom 2.5)"
    assert reports[2]["results"][0]["model"] == "graspsam (zoom 2.5) (zoom max side 0.2)"
    assert reports[3]["results"][0]["model"] == "graspsam (zoom 2.5) (zoom min side 40)"
    for bad, named in ((["--zoom", "0.5"], "zoom"),
                       (["--zoom", "2", "--zoom-max-side", "1.5"], "zoom_max_side"),
                       (["--zoom-max-side", "0.2"], "zoom_max_side"),
                       (["--zoom-min-side", "40"], "--zoom-min-side applies to the object zoom"),
                       (["--zoom", "2", "--zoom-min-side", "0"], "zoom_min_side")):
        assert main(["eval", "--model", "graspsam", "--data", f"jacquard:{jacquard}", "--splits", "all",
                     *bad, "--quiet"]) == 2
        assert named in capsys.readouterr().err


def test_eval_pictures_one_folder_per_model_dataset_and_prompt(jacquard, tmp_path, capsys):
    out = tmp_path / "pictures"
    rc = main(["eval", "--model", "oracle", "--data", f"jacquard:{jacquard}", "--splits", "all",
               "--prompt", "box,1point", "--pictures", str(out), "--json", str(tmp_path / "r.json"),
               "--quiet"])
    assert rc == 0
    report = json.loads((tmp_path / "r.json").read_text())
    for result in report["results"]:
        folder = out / "oracle" / "jacquard" / result["prompt"]
        rows = result["per_sample"]["all"]
        expected = {f"all_{i:05d}_{'hit' if ok else 'miss'}.jpg"
                    for i, ok in zip(rows["index"], rows["success"]["1"])}
        assert {p.name for p in folder.iterdir()} == expected and len(expected) == 14


def test_eval_several_seeds_gives_the_mean_and_each_draw(jacquard, tmp_path, capsys):
    out = tmp_path / "r.json"
    args = ["eval", "--model", "oracle", "--data", f"jacquard:{jacquard}", "--prompt", "1point,box",
            "--seed", "0-2", "--json", str(out), "--quiet"]
    assert main(args) == 0
    report = json.loads(out.read_text())
    # Clicks are drawn once per seed; a box is the same under every seed, so it runs once.
    assert [(r["prompt"], r["seed"]) for r in report["results"]] == [
        ("1point", 0), ("1point", 1), ("1point", 2), ("box", 0)]
    assert report["seed"] == [0, 1, 2]
    means = {m["prompt"]: m for m in report["seed_means"]}
    assert means["1point"]["seeds"] == [0, 1, 2] and means["1point"]["rates"]["base"]["1"] == 1.0
    assert "seeds" not in means["box"]
    text = capsys.readouterr().out
    assert "prompt seeds 0-2" in text and "(seed 0: 1.00, 1: 1.00, 2: 1.00)" in text
    # The per-seed results pair with another run of the same seeds, item by item.
    assert main(["compare", str(out), str(out)]) == 0
    assert "only A 0, only B 0" in capsys.readouterr().out
    # With pictures, each draw of clicks gets its own folder; the box, drawn once, does not.
    pics = tmp_path / "pictures"
    assert main(["eval", "--model", "oracle", "--data", f"jacquard:{jacquard}", "--prompt", "1point,box",
                 "--seed", "0,1", "--splits", "all", "--pictures", str(pics), "--quiet"]) == 0
    folder = pics / "oracle" / "jacquard"
    assert sorted(p.name for p in (folder / "1point").iterdir()) == ["seed_0", "seed_1"]
    assert len(list((folder / "1point" / "seed_1").glob("all_*_hit.jpg"))) == 14
    assert all(p.suffix == ".jpg" for p in (folder / "box").iterdir())


@pytest.mark.parametrize("seed", ["2-1", "a", "-1", "0,0", ""])
def test_eval_refuses_a_bad_seed_list(jacquard, seed, capsys):
    assert main(["eval", "--model", "oracle", "--data", f"jacquard:{jacquard}", "--seed", seed]) == 2
    assert "--seed" in capsys.readouterr().err


def test_parse_seeds_forms():
    from graspsam.apps.commands.eval import parse_seeds

    assert parse_seeds("3") == [3]
    assert parse_seeds("0-4,9") == [0, 1, 2, 3, 4, 9]
    assert parse_seeds(" 1, 5 ") == [1, 5]
