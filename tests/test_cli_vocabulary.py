"""The command line's one vocabulary: each old spelling still works for one release and names its
replacement on stderr; help text is plain text; the apps layer has no import circle and no file over
500 lines."""

from __future__ import annotations

import argparse
import ast
import json
import re
from pathlib import Path

import pytest

from graspsam.apps.cli import build_parser, main

APPS = Path(__file__).resolve().parents[1] / "src" / "graspsam" / "apps"


def _parse(argv: list[str]) -> dict:
    args = vars(build_parser().parse_args(argv))
    args.pop("func", None)
    return args


def _same_as(capsys, old: list[str], new: list[str], old_name: str, new_name: str) -> None:
    """``old`` parses to what ``new`` parses to, and only ``old`` prints the warning naming ``new_name``."""
    assert _parse(new) == _parse(old)
    err = capsys.readouterr().err
    assert f"{old_name} is deprecated" in err and f"use {new_name}" in err
    assert err.count("DeprecationWarning") == 1


# --- one test per old spelling ----------------------------------------------------------------------


def test_sim_eval_command_is_sim_eval_subcommand(capsys) -> None:
    pytest.importorskip("pybullet")
    common = ["--model", "oracle", "--scenes", "1", "--seed", "0", "--image-size", "128", "--prompt", "box",
              "--quiet", "--json", "-"]
    assert main(["sim-eval", *common]) == 0
    captured = capsys.readouterr()
    assert "'graspsam sim-eval' is deprecated" in captured.err and "use 'graspsam sim eval'" in captured.err
    old = json.loads(captured.out)
    assert main(["sim", "eval", *common]) == 0
    captured = capsys.readouterr()
    assert "deprecated" not in captured.err
    new = json.loads(captured.out)
    assert old["attempts"] == new["attempts"] == 1
    assert old["successes"] == new["successes"] and old["predictor"] == new["predictor"] == "oracle"


def test_predictor_is_model(capsys) -> None:
    _same_as(capsys, ["sim", "eval", "--predictor", "oracle"], ["sim", "eval", "--model", "oracle"],
             "--predictor", "--model")
    # The old command with its old option: both spellings of the past still reach the same place.
    assert _parse(["sim-eval", "--predictor", "oracle"])["model"] == "oracle"


def test_predictor_arg_is_model_arg(capsys) -> None:
    _same_as(capsys, ["sim", "eval", "--model", "oracle", "--model-arg", "a=1", "--predictor-arg", "b=2"],
             ["sim", "eval", "--model", "oracle", "--model-arg", "a=1", "--model-arg", "b=2"],
             "--predictor-arg", "--model-arg")


def test_sim_eval_without_a_model_is_a_usage_error(capsys) -> None:
    assert main(["sim", "eval", "--scenes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("graspsam sim eval: error:") and "--model NAME|CHECKPOINT" in err


def test_img_size_is_image_size(capsys) -> None:
    _same_as(capsys, ["train", "--img-size", "256"], ["train", "--image-size", "256"], "--img-size",
             "--image-size")
    assert main(["train", "--img-size", "256", "--print-config"]) == 0
    captured = capsys.readouterr()
    assert "img_size: 256" in captured.out and "use --image-size" in captured.err


def test_output_dir_is_out(tmp_path: Path, capsys) -> None:
    _same_as(capsys, ["train", "--output-dir", "runs/x"], ["train", "--out", "runs/x"],
             "--output-dir", "--out")
    assert main(["train", "--output-dir", str(tmp_path / "runs"), "--print-config"]) == 0
    captured = capsys.readouterr()
    assert f"output_dir: {tmp_path / 'runs'}" in captured.out and "use --out" in captured.err


def test_positional_out_of_sim_render_is_out(tmp_path: Path, capsys) -> None:
    missing = tmp_path / "missing.jsonl.gz"
    out = tmp_path / "data"
    assert main(["sim", "render", str(missing), str(out)]) == 2
    err = capsys.readouterr().err
    assert f"use --out {out}" in err and "missing.jsonl.gz" in err.split("error:")[-1]
    assert main(["sim", "render", str(missing), "--out", str(out)]) == 2
    assert "deprecated" not in capsys.readouterr().err
    assert main(["sim", "render", str(missing), str(out), "--out", str(out)]) == 2
    assert "given twice" in capsys.readouterr().err
    assert main(["sim", "render", str(missing)]) == 2
    assert "--out DIR" in capsys.readouterr().err


def test_positional_out_of_sim_generate_is_out(tmp_path: Path, capsys) -> None:
    from graspsam.apps.commands.common import resolve_out

    args = build_parser().parse_args(["sim", "generate", str(tmp_path / "d"), "--scenes", "1"])
    assert resolve_out(args) == str(tmp_path / "d")
    assert f"use --out {tmp_path / 'd'}" in capsys.readouterr().err
    # Through the command: the folder is taken, then the bad shard is what fails.
    assert main(["sim", "generate", str(tmp_path / "e"), "--shard", "1/1"]) == 2
    err = capsys.readouterr().err
    assert "use --out" in err and "shard" in err.split("error:")[-1]


def test_positional_out_of_convert_is_out(tmp_path: Path, capsys) -> None:
    missing = tmp_path / "missing.pth"
    assert main(["convert", str(missing), str(tmp_path / "model")]) == 2
    err = capsys.readouterr().err
    assert "use --out" in err and "missing.pth" in err.split("error:")[-1]
    assert not (tmp_path / "model").exists()


def test_no_progress_of_eval_is_quiet(capsys) -> None:
    base = ["eval", "--model", "oracle", "--data", "jacquard:/nowhere"]
    _same_as(capsys, [*base, "--no-progress"], [*base, "--quiet"], "--no-progress", "--quiet")


def test_no_progress_of_weights_download_is_quiet(capsys) -> None:
    _same_as(capsys, ["weights", "download", "mobile_sam", "--no-progress"],
             ["weights", "download", "mobile_sam", "--quiet"], "--no-progress", "--quiet")


def test_cache_size_still_bounds_the_images_kept(monkeypatch, capsys) -> None:
    pytest.importorskip("fastapi")
    uvicorn = pytest.importorskip("uvicorn")
    served = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: served.setdefault("app", app))
    assert main(["serve", "--model", "graspsam_tiny_rein", "--cache-size", "3"]) == 0
    err = capsys.readouterr().err
    assert "--cache-size 3 (encoded images per model) is deprecated" in err and "use --cache-mb" in err
    slots = served["app"].state.graspsam.slots
    assert [s.cache_items for s in slots.values()] == [3]
    assert main(["serve", "--model", "graspsam_tiny_rein", "--cache-size", "0"]) == 2
    assert "--cache-size must be >= 1" in capsys.readouterr().err
    served.clear()
    assert main(["serve", "--model", "graspsam_tiny_rein"]) == 0
    assert "deprecated" not in capsys.readouterr().err
    assert [s.cache_items for s in served["app"].state.graspsam.slots.values()] == [None]


def test_a_slot_with_an_image_count_keeps_that_many() -> None:
    import numpy as np

    from graspsam.apps.server import ModelSlot
    from graspsam.inference import GraspPredictor
    from inference_standin import StandInGraspSAM

    slot = ModelSlot("s", lambda: GraspPredictor(StandInGraspSAM()), cache_bytes=1 << 40, cache_items=2)
    rng = np.random.default_rng(0)
    with slot.lock:
        for key in "abc":
            slot.encode(key, rng.integers(0, 255, (40, 50, 3), dtype=np.uint8))
    assert list(slot.cache) == ["b", "c"]


@pytest.mark.parametrize(("old", "new"), [("points10", "10points"), ("point1", "1point"),
                                          ("10point", "10points")])
def test_old_prompt_kinds_of_sim_eval_and_train(old: str, new: str, capsys) -> None:
    assert _parse(["sim", "eval", "--model", "oracle", "--prompt", old])["prompt"] == new
    err = capsys.readouterr().err
    assert f"--prompt {old} is deprecated" in err and f"use --prompt {new}" in err
    assert _parse(["train", "--prompt", old])["prompt"] == new
    assert f"use --prompt {new}" in capsys.readouterr().err


def test_old_prompt_kinds_of_eval(tmp_path: Path, capsys) -> None:
    from test_eval_cli import _write_jacquard

    root = tmp_path / "jacquard"
    _write_jacquard(root, n_seen=2, n_unseen=1)
    report = tmp_path / "r.json"
    assert main(["eval", "--model", "oracle", "--data", f"jacquard:{root}", "--prompt", "points10,point1",
                 "--quiet", "--json", str(report)]) == 0
    err = capsys.readouterr().err
    assert "use --prompt 10points" in err and "use --prompt 1point" in err
    assert [r["prompt"] for r in json.loads(report.read_text())["results"]] == ["10points", "1point"]


def test_prompt_kinds_a_command_does_not_take_are_refused(capsys) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["sim", "eval", "--model", "oracle", "--prompt", "mixed"])
    assert "does not apply here" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--prompt", "text"])
    assert "choose from 1point, 3points, 5points, 10points, box, mixed" in capsys.readouterr().err
    assert main(["eval", "--model", "oracle", "--data", "jacquard:/x", "--prompt", "points7"]) == 2
    assert "choose from 1point, 3points" in capsys.readouterr().err


# --- help text ----------------------------------------------------------------------------------------

# reST literals and roles, Markdown code spans and bold: markup a terminal shows as it is.
MARKUP = re.compile(r"``|`[^`\n]+`|:[a-z]+:`|\*\*[^*\n]+\*\*")


def _parsers(parser: argparse.ArgumentParser, path: str):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, f"{path} {name}")


def test_the_markup_check_finds_markup() -> None:
    for text in ("see ``x``", "a :class:`Prompt`", "use `graspsam x`", "**bold**", ":mod:`graspsam`"):
        assert MARKUP.search(text), text
    assert not MARKUP.search("plain: 'sim annotate' followed by --out DIR (x, y) 10%")


def test_help_text_is_plain_text() -> None:
    parsers = dict(_parsers(build_parser(), "graspsam"))
    assert {"graspsam sim eval", "graspsam sim-eval", "graspsam weights download"} <= set(parsers)
    found = []
    for path, parser in parsers.items():
        texts = [parser.format_help(), parser.description or "", parser.epilog or ""]
        texts += [a.help for a in parser._actions if isinstance(a.help, str)]
        for text in texts:
            found += [f"{path}: {m.group(0)!r}" for m in MARKUP.finditer(text)]
    assert not found, "markup in help text:\n" + "\n".join(found)


# --- layout of the apps package ------------------------------------------------------------------------


def test_no_command_imports_the_cli() -> None:
    offenders = []
    for path in sorted((APPS / "commands").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            if any(n == "graspsam.apps.cli" or n.startswith("graspsam.apps.cli.") for n in names):
                offenders.append(f"{path.name}:{node.lineno}")
    assert not offenders, offenders


def test_no_apps_file_is_over_500_lines() -> None:
    sizes = {str(p.relative_to(APPS)): len(p.read_text().splitlines()) for p in APPS.rglob("*.py")}
    assert "server/routes.py" in sizes
    assert {p: n for p, n in sizes.items() if n > 500} == {}


def test_endpoints_are_module_level_routes() -> None:
    pytest.importorskip("fastapi")
    import inspect

    from graspsam.apps.server import create_app
    from graspsam.apps.server.routes import router

    paths = {r.path for r in router.routes}
    assert paths == {"/", "/api/health", "/api/models", "/api/images", "/api/predict"}
    body = inspect.getsource(create_app).split('"""')[-1]  # the code after the docstring
    assert len(body.strip().splitlines()) <= 25
