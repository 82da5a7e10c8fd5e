"""The bundled ``graspsam_default``: ships in the package, loads offline, gives grasps on the example."""

from __future__ import annotations

import argparse
import json
import socket
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from graspsam.modeling.registry import (
    DEFAULT_MODEL,
    bundled_model_path,
    create_model,
    list_models,
    model_card,
    model_info,
)

ASSETS = Path(__file__).resolve().parents[1] / "src" / "graspsam" / "assets"


@pytest.fixture
def offline(monkeypatch, tmp_path):
    """No network and an empty weights cache: anything that tries to download fails loudly."""

    def refuse(*args, **kwargs):
        raise AssertionError("the bundled model must load without network access")

    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setenv("GRASPSAM_HOME", str(tmp_path / "empty_cache"))


@pytest.fixture(scope="module")
def model():
    return create_model(DEFAULT_MODEL)


def test_bundled_files_are_package_data_of_a_few_megabytes():
    path = bundled_model_path(DEFAULT_MODEL)
    assert path.parent.name == "weights" and list_models()[0] == DEFAULT_MODEL
    size_mb = path.stat().st_size / 1e6
    assert 1 < size_mb < 25, size_mb
    card = model_card()
    assert "simulat" in card.lower() and "limitations" in card.lower()
    config = json.loads((path.parent / "config.json").read_text())
    assert config["format"] == "graspsam" and config["contents"] == "full"
    assert config["config"]["backbone"] == "mobile_sam_sim"


def test_unknown_name_is_a_clear_error():
    assert bundled_model_path("not_a_model") is None
    with pytest.raises(ValueError, match="not_a_model"):
        create_model("not_a_model")
    with pytest.raises(ValueError, match="not_a_model"):
        model_info("not_a_model")


def test_model_info_gives_architecture_weights_and_preprocessing():
    info = model_info(DEFAULT_MODEL)
    assert info.weights == bundled_model_path(DEFAULT_MODEL)
    assert info.config.backbone == "mobile_sam_sim" and info.img_size == 256
    assert info.resize == "longest_side_pad"  # MobileSAM family
    arch = model_info("graspsam_efficient_sam_vitt_rein")
    assert arch.weights is None and arch.img_size == 1024 and arch.resize == "stretch"
    with pytest.raises(ValueError, match="cannot be overridden"):
        create_model(DEFAULT_MODEL, fusion_dim=8)


def test_loads_offline_and_the_name_resolves_through_the_predictor(offline):
    from graspsam.inference.loading import load_model

    a = create_model(DEFAULT_MODEL)
    b = load_model(DEFAULT_MODEL)
    assert a.config.backbone == b.config.backbone == "mobile_sam_sim" and a.img_size == 256
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    # Trained weights, not a random init: the frozen SAM differs from the seeded random backbone.
    from graspsam.modeling.backbones import build_sam

    random_sam = build_sam("mobile_sam_sim").state_dict()
    key = "image_encoder.patch_embed.seq.0.c.weight"
    assert key in random_sam, sorted(random_sam)[:5]
    assert not np.allclose(sa["sam." + key].numpy(), random_sam[key].numpy())


def test_gives_grasps_on_the_bundled_example(model, offline):
    from graspsam.inference.predictor import GraspPredictor

    scene = json.loads((ASSETS / "example_scene.json").read_text())
    image = np.asarray(Image.open(ASSETS / scene["image"]).convert("RGB"))
    predictor = GraspPredictor(model)
    predictor.set_image(image)
    h, w = image.shape[:2]
    for obj in scene["objects"][:2]:
        res = predictor.predict(box=obj["box"], top_k=3)
        assert res.mask.shape == (h, w)
        g = res.grasps
        assert len(g) >= 1, f"no grasp for {obj['name']}"
        assert np.isfinite(g.center).all() and (g.width > 0).all()
        assert (g.center[:, 0] >= 0).all() and (g.center[:, 0] < w).all()
        assert (g.center[:, 1] >= 0).all() and (g.center[:, 1] < h).all()
        again = predictor.predict(box=obj["box"], top_k=3)
        np.testing.assert_allclose(again.grasps.center, g.center)


def test_follows_the_prompt_on_the_bundled_example(model, offline):
    """Each object's click and box give a grasp on that object: a prompt-blind model fails this."""
    from graspsam.inference.predictor import GraspPredictor

    scene = json.loads((ASSETS / "example_scene.json").read_text())
    image = np.asarray(Image.open(ASSETS / scene["image"]).convert("RGB"))
    predictor = GraspPredictor(model)
    predictor.set_image(image)
    centres = []
    for obj in scene["objects"]:
        x0, y0, x1, y1 = obj["box"]
        for res in (predictor.predict(box=obj["box"]),
                    predictor.predict(point_coords=[obj["point"]], point_labels=[1])):
            assert len(res.grasps) >= 1, obj["name"]
            cx, cy = res.grasps.center[0]
            assert x0 <= cx <= x1 and y0 <= cy <= y1, (obj["name"], res.prompt.kind, (cx, cy))
            ys, xs = np.nonzero(res.mask)
            assert len(xs) > 0, obj["name"]
            # Most of the mask lies inside the object's box (the boxes of touching objects overlap).
            assert np.mean((xs >= x0) & (xs <= x1) & (ys >= y0) & (ys <= y1)) > 0.7, obj["name"]
            centres.append((cx, cy))
    assert len({(round(x), round(y)) for x, y in centres}) >= len(scene["objects"])


def test_recipe_eval_dry_run_prints_and_writes_nothing(tmp_path, monkeypatch, capsys):
    """``scripts/default_model.py eval --dry-run`` lists the work and leaves the results alone."""
    import argparse

    recipe = _recipe_script()
    monkeypatch.setattr(recipe, "RUNS", tmp_path)
    args = argparse.Namespace(dry_run=True, models="oracle", reuse=False, skip_sim=False)
    recipe.stage_eval(args)
    printed = capsys.readouterr().out
    assert "grasp success of oracle" in printed and "sim eval --model oracle" in printed
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []


def test_recipe_eval_dry_run_of_a_reranked_row_uses_depth(tmp_path, monkeypatch, capsys):
    import argparse

    recipe = _recipe_script()
    monkeypatch.setattr(recipe, "RUNS", tmp_path)
    recipe.stage_eval(argparse.Namespace(dry_run=True, models="graspsam_rerank", reuse=False, skip_sim=False))
    printed = capsys.readouterr().out
    assert "grasp success of graspsam_rerank on single, clutter, clutter_dense (with depth)" in printed
    assert printed.count("sim eval --model graspsam") == 4  # 2 seeds, as predicted and +2 cm
    assert "rerank=" in printed and "grasp_outcome_default" in printed


def test_markdown_gives_a_physical_only_row_dashes():
    recipe = _recipe_script()
    cfg = {"test_sets": {"single": {}}, "sim_seeds": [0], "sim_clearance": None}
    grasp = {recipe.ROWS["graspsam"]: {"single": {"samples": {"base": 2, "new": 2}, "base": 0.5, "new": 1.0,
                                                   "h": 0.667}}}
    run = {"success_rate": 0.8, "interval_95": [0.7, 0.9],
           "per_seed": {"0": {"successes": 8, "attempts": 10}}}
    sim = {recipe.ROWS["graspsam"]: run, recipe.ROWS["graspsam_rerank"]: run}
    table = recipe._markdown(grasp, sim, {}, cfg).splitlines()
    assert table[2].startswith("| GraspSAM (ours, bundled) | 50.0 (n=2) | 100.0 (n=2) | 66.7 |")
    assert table[3] == "| GraspSAM + outcome reranker | - | - | - | 80.0 [70.0-90.0] (8/10) |"


def test_bundled_outcome_model_reranks_the_bundled_example(model, offline):
    """The shipped reranker, on the example's metric depth and camera, keeps each grasp on its object."""
    from graspsam.inference.poses import depth_to_metres
    from graspsam.inference.predictor import GraspPredictor
    from graspsam.inference.reranker import GraspReranker
    from graspsam.modeling.grasp_outcome import DEFAULT_OUTCOME_MODEL, bundled_outcome_path

    path = bundled_outcome_path()
    assert path.is_file() and path.stat().st_size < 10e6
    reranker = GraspReranker(DEFAULT_OUTCOME_MODEL)
    facts = reranker.model.header["training"]
    assert facts["val_auc"] > 0.8 and facts["trials"]["train"] > 1000
    assert not reranker.model.config.prompt_channel  # the bundled model works from any prompt kind
    scene = json.loads((ASSETS / "example_scene.json").read_text())
    image = np.asarray(Image.open(ASSETS / scene["image"]).convert("RGB"))
    depth = depth_to_metres(np.asarray(Image.open(ASSETS / scene["depth"])), scene["depth_scale"])
    predictor = GraspPredictor(model)
    predictor.set_image(image, depth=depth)
    for obj in scene["objects"]:
        x0, y0, x1, y1 = obj["box"]
        res = predictor.predict(point_coords=[obj["point"]], point_labels=[1], top_k=10)
        best = reranker.rerank(res.grasps, res.mask, depth, scene["intrinsics"], top_k=3, prompt=res.prompt)
        assert len(best) == 3 and 0.0 < best.quality[0] <= 1.0 and np.all(np.diff(best.quality) <= 0)
        cx, cy = best.center[0]
        assert x0 <= cx <= x1 and y0 <= cy <= y1, (obj["name"], (cx, cy))


def _recipe_script():
    import importlib.util

    script = Path(__file__).resolve().parents[1] / "scripts" / "default_model.py"
    spec = importlib.util.spec_from_file_location("default_model_script", script)
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    return recipe


def test_data_recipe_renders_every_set_from_a_committed_manifest(capsys):
    """Every set of data.yaml has a manifest (its own, or a prefix of another's), the physics stage
    writes only the sets that have no ``manifest:`` of another, and the data stage renders all."""
    import yaml

    root = Path(__file__).resolve().parents[1]
    cfg = yaml.safe_load((root / "configs" / "default_model" / "data.yaml").read_text())
    recipe = _recipe_script()
    for name, spec in cfg["sets"].items():
        own = spec.get("manifest", name)
        assert "kind" in cfg["sets"][own], name  # a prefix names a set with physics of its own
        if "manifest" in spec:  # a prefix of another set's scenes, or all of them in another look
            assert spec["scenes"] < cfg["sets"][own]["scenes"] if "scenes" in spec else spec["appearance"]
    args = argparse.Namespace(dry_run=True, workers=None, appearance=None)
    recipe.stage_annotate(args)
    annotated = [line for line in capsys.readouterr().out.splitlines() if " sim annotate " in line]
    assert len(annotated) == sum(1 for spec in cfg["sets"].values() if "manifest" not in spec)
    recipe.stage_data(argparse.Namespace(dry_run=True, workers=None, appearance="randomized"))
    rendered = [line for line in capsys.readouterr().out.splitlines() if " sim render " in line]
    assert len(rendered) == len(cfg["sets"])
    own_look = {spec["out"]: spec["appearance"] for spec in cfg["sets"].values() if "appearance" in spec}
    assert own_look, "the recipe trains on a second look of its scenes"
    for line in rendered:
        out = line.split(" --out ")[1].split()[0]
        appearance = line.split(" --appearance ")[1].split()[0] if " --appearance " in line else "plain"
        if out in own_look:  # a set's own appearance wins over --appearance
            assert appearance == str(root / own_look[out]) and (root / own_look[out]).is_file(), line
            assert " --seed " in line, line
        else:
            assert appearance == ("randomized" if out.startswith("data_sim/train_") else "plain"), line
    assert any("train_clutter.jsonl.gz --out data_sim/train_clutter450" in line and "--scenes 450" in line
               for line in rendered)


def _report(dataset: str, prompt: str, split: str, successes: list[bool], **extra) -> dict:
    """A minimal `graspsam eval` report of one set and prompt, with top-1 per-sample outcomes."""
    rows = {"index": list(range(len(successes))), "success": {"1": successes}}
    return {"model": "m", "dataset": dataset, "prompt": prompt, "seed": 0, "rates": {},
            "top_k": {"1": {}}, "metric": {"top_k": [1]}, "per_sample": {split: rows}, **extra}


def test_recipe_pairs_graspsam_with_each_baseline_on_the_same_items(tmp_path, monkeypatch):
    """The eval stage's paired table: per test set and for sim-eval, only-GraspSAM / only-baseline counts
    and the exact McNemar p; sets without per-sample outcomes are dashes."""
    recipe = _recipe_script()
    monkeypatch.setattr(recipe, "RUNS", tmp_path)
    cfg = recipe._eval_config()
    (tmp_path / "eval").mkdir()

    def grasp(successes):
        return {"single": _report("single", "10points", "base", successes),
                "clutter": {"model": "m", "dataset": "clutter", "rates": {}}}  # an older file's set

    def sim(seed, successes):
        return {"config": {"seed": seed}, "attempt_log": [
            {"scene": i, "target": "t", "success": ok} for i, ok in enumerate(successes)]}

    write = lambda name, obj: (tmp_path / "eval" / name).write_text(json.dumps(obj))  # noqa: E731
    write("grasp_graspsam.json", grasp([True] * 9 + [False]))
    write("grasp_grconvnet.json", grasp([False] * 6 + [True] * 3 + [False]))
    for seed in cfg["sim_seeds"]:
        write(f"sim_eval_graspsam_seed{seed}.json", sim(seed, [True, True, False]))
        write(f"sim_eval_grconvnet_seed{seed}.json", sim(seed, [True, False, False]))
    paired = recipe._paired(cfg)
    assert list(paired) == ["graspsam vs grconvnet"]
    cells = paired["graspsam vs grconvnet"]
    assert (cells["single"]["only_a"], cells["single"]["only_b"]) == (6, 0)
    assert cells["single"]["p_value"] == pytest.approx(2 / 64)
    assert "clutter" not in cells
    assert cells["sim_eval"]["only_a"] == len(cfg["sim_seeds"])
    table = recipe._paired_markdown(paired, cfg).splitlines()
    assert table[2].startswith("| GraspSAM (ours, bundled) | GR-ConvNet (two-stage) | 6 / 0 (p = 0.031) "
                               "| - |")


def test_recipe_real_stage_scores_each_model_on_every_real_set(tmp_path, monkeypatch, capsys):
    """The real-photograph validation: one ``graspsam eval`` per model over all the real sets, every
    prompt kind and top-k of eval.yaml; the table reads the reports back."""
    recipe = _recipe_script()
    monkeypatch.setattr(recipe, "RUNS", tmp_path)
    cfg = {**recipe._eval_config(), "real_test": {"cornell_test": f"cornell:{tmp_path / 'absent'}"}}
    monkeypatch.setattr(recipe, "_eval_config", lambda: cfg)
    recipe.stage_real(argparse.Namespace(dry_run=True, models=None, reuse=False))
    lines = [line for line in capsys.readouterr().out.splitlines() if " eval " in line]
    assert len(lines) == len(cfg["real_models"])
    for line in lines:
        assert all(f"--data {spec}" in line for spec in cfg["real_validation"].values())
        assert f"--prompt {','.join(cfg['real_prompts'])}" in line and "--splits all" in line
    assert not (tmp_path / "eval").exists()
    (tmp_path / "eval").mkdir()
    result = {"dataset": "cornell", "prompt": "box", "samples": {"all": 49},
              "rates": {"all": {"1": 0.5, "5": 0.75}}}
    (tmp_path / "eval" / "real_graspsam.json").write_text(json.dumps({"results": [result]}))
    table = recipe.real_table(cfg, ["graspsam"])
    assert "| graspsam | cornell_val | 49 | - | - | 50.0 (75.0) |" in table


def test_bundle_keeps_the_model_it_replaces_once(tmp_path, monkeypatch):
    """The bundle stage keeps the replaced bundle as a model folder for the before / after rows, and a
    second bundle of the same run leaves it alone (it must not take the new model for the old one)."""
    recipe = _recipe_script()
    weights, previous = tmp_path / "weights", tmp_path / "runs" / "previous"
    assert not recipe.keep_previous(weights, previous) and not previous.exists()  # nothing bundled yet
    weights.mkdir()
    (weights / f"{recipe.BUNDLE_NAME}.safetensors").write_bytes(b"old weights")
    (weights / "config.json").write_text('{"config": "old"}')
    assert recipe.keep_previous(weights, previous)
    assert (previous / "model.safetensors").read_bytes() == b"old weights"
    assert (previous / "config.json").read_text() == '{"config": "old"}'
    (weights / f"{recipe.BUNDLE_NAME}.safetensors").write_bytes(b"new weights")
    assert not recipe.keep_previous(weights, previous)
    assert (previous / "model.safetensors").read_bytes() == b"old weights"
    # The eval stage scores the previous bundle only where it was kept.
    cfg = {**recipe._eval_config(), "previous": str(previous)}
    assert recipe._models(cfg)["graspsam_previous"] == (str(previous), {})
    assert "graspsam_previous" not in recipe._models({**cfg, "previous": str(tmp_path / "absent")})


def test_real_section_pairs_the_bundle_with_the_model_it_replaced(tmp_path, monkeypatch):
    """The card's real section pairs the bundle with the previous one on the same Cornell scenes: per
    prompt kind, the scenes only one side got right and the exact McNemar p; pairs with a missing
    report are left out."""
    recipe = _recipe_script()
    monkeypatch.setattr(recipe, "RUNS", tmp_path)
    cfg = recipe._eval_config()
    (tmp_path / "eval").mkdir()

    def report(successes):
        return {"results": [_report("cornell", kind, "all", successes, samples={"all": len(successes)})
                            for kind in cfg["real_prompts"]]}

    assert recipe.real_paired(cfg) == ""
    (tmp_path / "eval" / "real_graspsam.json").write_text(json.dumps(report([True] * 7 + [False])))
    (tmp_path / "eval" / "real_graspsam_previous.json").write_text(
        json.dumps(report([False] * 6 + [True, True])))
    lines = recipe.real_paired(cfg).splitlines()
    assert len(lines) == 3  # one pair: the baselines' reports are missing
    assert lines[2].startswith("| `graspsam` | `graspsam_previous` | 6 / 1 (p = 0.125) |")


def test_finetune_stage_continues_stage_two_on_both_looks(capsys):
    """Stage 2b runs `graspsam train` on stage 2's config with finetune.yaml's overrides: it starts from
    stage 2's export, trains on every training set of both looks that data.yaml renders, and is the run
    the bundle is made from. The overrides apply to the config as they are written."""
    import shlex

    import yaml

    from graspsam.training.config import apply_overrides, load_config

    recipe = _recipe_script()
    root = Path(__file__).resolve().parents[1]
    recipe.stage_finetune(argparse.Namespace(dry_run=True, overrides=[]))
    cmd = shlex.split(capsys.readouterr().out.strip().removeprefix("+ "))
    assert cmd[cmd.index("train") + 1] == str(root / "configs" / "default_model" / "graspsam.yaml")
    config = apply_overrides(load_config(cmd[cmd.index("train") + 1]), cmd[cmd.index("train") + 2:])
    assert config.model.init_weights == "runs/default_model/graspsam/export"
    data = yaml.safe_load((root / "configs" / "default_model" / "data.yaml").read_text())
    rendered = {spec["out"] for name, spec in data["sets"].items()
                if name.startswith("train_") and name != "train_clutter450"}
    assert {d.partition(":")[2] for d in config.data.datasets} == rendered
    assert any("appearance" in data["sets"][n] for n in data["sets"] if data["sets"][n]["out"] in rendered)
    assert Path(config.trainer.output_dir) == recipe._bundled_run()


def test_finetune_stage_trains_every_prompt_kind_a_user_gives(capsys):
    """Stage 2b draws one click as well as boxes and ten clicks: the kind users give most."""
    import shlex

    from graspsam.training.config import apply_overrides, load_config

    recipe = _recipe_script()
    recipe.stage_finetune(argparse.Namespace(dry_run=True, overrides=[]))
    cmd = shlex.split(capsys.readouterr().out.strip().removeprefix("+ "))
    config = apply_overrides(load_config(cmd[cmd.index("train") + 1]), cmd[cmd.index("train") + 2:])
    assert set(config.prompt.train) == {"box", "10points", "1point"}


def test_baselines_stage_continues_each_baseline_as_stage_2b_continues_graspsam(capsys):
    """Each baseline is trained, then continued from its export on the same sets as GraspSAM's stage 2b
    into a run of its own, and that continued run is the one the eval and real stages score."""
    import shlex

    import yaml

    from graspsam.training.config import apply_overrides, load_config

    recipe = _recipe_script()
    root = Path(__file__).resolve().parents[1]
    recipe.stage_baselines(argparse.Namespace(dry_run=True, overrides=[]))
    cmds = [shlex.split(line.removeprefix("+ ")) for line in capsys.readouterr().out.strip().splitlines()]
    assert len(cmds) == 2 * len(recipe.BASELINES)
    configs = [apply_overrides(load_config(c[c.index("train") + 1]), c[c.index("train") + 2:]) for c in cmds]
    finetune = apply_overrides(load_config(root / "configs" / "default_model" / "graspsam.yaml"),
                               recipe._finetune_overrides()[1])
    evals = yaml.safe_load((root / "configs" / "default_model" / "eval.yaml").read_text())
    for arch, (base, continued) in zip(recipe.BASELINES, zip(configs[::2], configs[1::2])):
        assert base.model.arch == continued.model.arch == arch
        assert base.model.init_weights is None
        assert continued.model.init_weights == f"{base.trainer.output_dir}/export"
        assert continued.trainer.output_dir != base.trainer.output_dir
        assert list(continued.data.datasets) == list(finetune.data.datasets)
        assert 0 < continued.trainer.max_steps and continued.trainer.max_minutes
        assert evals[arch] == f"{continued.trainer.output_dir}/export"
        assert f"{continued.trainer.output_dir}/export" in evals["real_models"][arch]


def test_real_stage_scores_the_kept_aside_photographs_apart_where_they_are(tmp_path, monkeypatch, capsys):
    """``real_test`` (photographs kept aside) gets reports of its own beside the validation ones, and the
    card a section of its own; without its folders the stage scores the validation photographs only and
    says so."""
    recipe = _recipe_script()
    monkeypatch.setattr(recipe, "RUNS", tmp_path)
    cfg = recipe._eval_config()
    assert cfg["real_test"] and set(cfg["real_test"]).isdisjoint(cfg["real_validation"])
    test_root = tmp_path / "cornell_test"
    (tmp_path / "cornell_val").mkdir()  # the validation folders are required; the test ones are not
    cfg = {**cfg, "real_validation": {"cornell_val": f"cornell:{tmp_path / 'cornell_val'}"},
           "real_test": {"cornell_test": f"cornell:{test_root}"}}
    monkeypatch.setattr(recipe, "_eval_config", lambda: cfg)
    monkeypatch.setattr(recipe, "_run", lambda cmd, dry_run: print("+ " + " ".join(cmd)))
    args = argparse.Namespace(dry_run=False, models="graspsam", reuse=False)
    recipe.stage_real(args)
    out = capsys.readouterr().out
    assert "not here" in out and f"--data cornell:{test_root}" not in out
    assert "real_test_graspsam.json" not in out and "real_graspsam.json" in out
    assert f"--data cornell:{tmp_path / 'cornell_val'}" in out
    test_root.mkdir()
    recipe.stage_real(args)
    lines = [line for line in capsys.readouterr().out.splitlines() if " eval " in line]
    assert len(lines) == 2
    assert f"--data cornell:{test_root}" in lines[1] and lines[1].endswith("real_test_graspsam.json")
    assert all(spec not in lines[1] for spec in cfg["real_validation"].values())
    assert recipe.real_test_section(cfg) == ""
    (tmp_path / "eval").mkdir(exist_ok=True)
    result = {"dataset": "cornell", "prompt": "box", "samples": {"all": 48},
              "rates": {"all": {"1": 0.625, "5": 0.75}}}
    (tmp_path / "eval" / "real_test_graspsam.json").write_text(json.dumps({"results": [result]}))
    section = recipe.real_test_section(cfg)
    assert "kept aside" in section and "| graspsam | cornell_test | 48 | - | - | 62.5 (75.0) |" in section
    assert recipe.real_table(cfg, ["graspsam"]).count("\n") == 1  # no validation report: the head only


def test_eval_scores_stage_two_alone_where_its_model_is(tmp_path):
    """The "stage 2 only" rows (eval.yaml's ``plain``) are scored, and paired with the bundle, only where
    stage 2's model is present."""
    recipe = _recipe_script()
    cfg = recipe._eval_config()
    assert "graspsam_plain" not in recipe._models({**cfg, "plain": str(tmp_path / "absent")})
    (tmp_path / "stage2").mkdir()
    assert recipe._models({**cfg, "plain": str(tmp_path / "stage2")})["graspsam_plain"] == (
        str(tmp_path / "stage2"), {})
    assert ("graspsam", "graspsam_plain") in recipe.PAIRED
    assert {"graspsam_plain", "graspsam_plain_zoom_tta"} <= set(cfg["real_models"])
    assert ("graspsam", "graspsam_plain") in recipe.REAL_PAIRED
