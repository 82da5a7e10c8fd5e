"""Broken model files given to the command line: an error that names the file and the problem (exit 2),
never a traceback, and absurd sizes refused before anything is built."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from graspsam.apps.cli import main


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from graspsam.modeling.registry import build_graspsam
    from graspsam.modeling.serialization import save_graspsam

    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("models") / "tiny"
    save_graspsam(build_graspsam("graspsam_tiny_rein"), out)
    return out


@pytest.fixture()
def image(tmp_path: Path) -> Path:
    Image.fromarray(np.zeros((24, 32, 3), np.uint8)).save(tmp_path / "x.png")
    return tmp_path / "x.png"


def _copy(saved: Path, dest: Path, edit=None) -> Path:
    shutil.copytree(saved, dest)
    if edit is not None:
        header = json.loads((dest / "config.json").read_text())
        edit(header)
        (dest / "config.json").write_text(json.dumps(header))
    return dest


def _fails(capsys, argv: list[str], *messages: str) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for message in messages:
        assert message in err, err
    return err


def test_config_json_that_is_a_list(saved: Path, image: Path, tmp_path: Path, capsys) -> None:
    bad = _copy(saved, tmp_path / "listcfg")
    (bad / "config.json").write_text("[1, 2]")
    _fails(capsys, ["predict", str(image), "--point", "1,1", "--model", str(bad)],
           "config.json must be a JSON object", "got a list")
    bad2 = _copy(saved, tmp_path / "listinner", lambda h: h.update(config=[1, 2]))
    _fails(capsys, ["predict", str(image), "--point", "1,1", "--model", str(bad2)],
           "'config' must be a JSON object")


def test_safetensors_header_that_is_a_list(saved: Path, image: Path, tmp_path: Path, capsys) -> None:
    from safetensors.torch import load_file, save_file

    path = tmp_path / "listhdr.safetensors"
    save_file(load_file(str(saved / "model.safetensors")), str(path), metadata={"graspsam": "[1, 2]"})
    _fails(capsys, ["predict", str(image), "--point", "1,1", "--model", str(path)],
           f"the 'graspsam' header of {path} must be a JSON object")


def test_sam_source_or_sam_checkpoint_of_random_bytes(
    saved: Path, image: Path, tmp_path: Path, capsys
) -> None:
    junk = tmp_path / "random.pt"
    junk.write_bytes(b"\x80\x02\x87." + bytes(range(256)))  # a pickle that pops an empty stack
    bad = _copy(saved, tmp_path / "badsrc", lambda h: h.update(sam_source=str(junk)))
    _fails(capsys, ["predict", str(image), "--point", "1,1", "--model", str(bad)],
           f"could not read {junk} as a torch checkpoint")
    _fails(capsys, ["export", "graspsam_tiny_rein", "--out", str(tmp_path / "ex"),
                    "--sam-checkpoint", str(junk)], f"could not read {junk} as a torch checkpoint")


@pytest.mark.parametrize(("key", "value"), [("rein_tokens", 1_000_000_000), ("fusion_dim", 1_000_000)])
def test_absurd_config_sizes_are_refused_before_building(
    saved: Path, image: Path, tmp_path: Path, capsys, key: str, value: int
) -> None:
    bad = _copy(saved, tmp_path / key, lambda h: h["config"].update({key: value}))
    t0 = time.perf_counter()
    _fails(capsys, ["predict", str(image), "--point", "1,1", "--model", str(bad)],
           f"{key} is {value}; at most")
    assert time.perf_counter() - t0 < 5  # refused from the config, nothing allocated or built


def test_train_config_with_absurd_sizes(tmp_path: Path, capsys) -> None:
    pytest.importorskip("lightning")
    root = Path(__file__).resolve().parents[1]
    for override in ("model.fusion_dim=1000000", "model.img_size=1000000"):
        _fails(capsys, ["train", str(root / "configs" / "smoke_tiny.yaml"), "--data", f"jacquard:{tmp_path}",
                        override], override.split("=")[0])


@pytest.mark.parametrize("kind", ["truncated", "garbage"])
def test_sim_eval_predictor_of_a_damaged_safetensors(saved: Path, tmp_path: Path, capsys, kind: str) -> None:
    pytest.importorskip("pybullet")
    data = (saved / "model.safetensors").read_bytes()
    path = tmp_path / f"{kind}.safetensors"
    path.write_bytes(data[: len(data) // 3] if kind == "truncated" else bytes(range(256)) * 8)
    _fails(capsys, ["sim", "eval", "--model", str(path), "--scenes", "1", "--seed", "0", "--quiet"],
           f"{path} is not a safetensors file")


def test_train_overrides_after_data_as_in_the_readme(tmp_path: Path, capsys) -> None:
    pytest.importorskip("yaml")
    import yaml

    root = Path(__file__).resolve().parents[1]
    # The README's command, with --print-config so nothing is trained.
    argv = ["train", str(root / "configs" / "graspsam_paper.yaml"), "--data", f"jacquard:{tmp_path}",
            "optim.lr=3e-5", "trainer.epochs=3", "--print-config"]
    assert main(argv) == 0, capsys.readouterr().err
    config = yaml.safe_load(capsys.readouterr().out)
    assert config["optim"]["lr"] == 3e-5 and config["trainer"]["epochs"] == 3
    assert config["data"]["datasets"] == [f"jacquard:{tmp_path}"]
    with pytest.raises(SystemExit):  # a stray word is still an error, as is an unknown option
        main(["train", str(root / "configs" / "graspsam_paper.yaml"), "--data", "x:y", "stray"])
    assert "unrecognized arguments: stray" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["predict", "x.png", "--point", "1,1", "a=b"])
    assert "unrecognized arguments: a=b" in capsys.readouterr().err


def test_python_dash_m_reports_usage_errors_without_a_traceback(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    src = Path(__file__).resolve().parents[1] / "src"
    env = {**os.environ, "PYTHONPATH": f"{src}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    run = subprocess.run([sys.executable, "-m", "graspsam.apps.cli", "predict", str(tmp_path / "none.png"),
                          "--point", "1,1"], capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr
    assert "none.png does not exist" in run.stderr


def test_predict_with_a_pickle_only_grounding_folder(image: Path, tmp_path: Path, capsys) -> None:
    pytest.importorskip("transformers")
    folder = tmp_path / "gdino"
    folder.mkdir()
    (folder / "config.json").write_text("{}")
    torch.save({"w": torch.zeros(1)}, folder / "pytorch_model.bin")
    err = _fails(capsys, ["predict", str(image), "--text", "mug", "--model", "graspsam_tiny_rein",
                          "--grounding-model", str(folder)], "only safetensors weights", "pytorch_model.bin")
    assert "weights_only" not in err
