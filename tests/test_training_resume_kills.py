"""A run killed by SIGKILL again and again, at any moment (right after a step checkpoint on an epoch's
last batch, right after the epoch-end checkpoint, during validation, between checkpoints), then
resumed each time, ends exactly where an unbroken run ends: every tensor and the step count."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("lightning")

from graspsam.training.engine import load_training_checkpoint

HERE = Path(__file__).resolve().parent
SCRIPT = HERE / "_resume_kill_run.py"
# (hook, global step): 3 batches an epoch, last.ckpt every 2 steps and at each epoch's end.
KILLS = [
    ("batch_end", 6),  # right after epoch 2's last batch (a checkpoint step), before its validation
    ("validation_batch", 9),  # during epoch 3's validation
    ("epoch_end", 9),  # right after epoch 3's end-of-epoch checkpoint
    ("batch_end", 10),  # mid epoch, right after a step checkpoint
    ("batch_end", 13),  # between checkpoints: step 13 is trained again
    ("validation_end", 15),  # right after a best checkpoint, before the epoch's last.ckpt
    ("epoch_end", 15),  # right after an epoch-end checkpoint, once more
]


def _run(out: Path, hook: str = "none", step: int = 0) -> subprocess.CompletedProcess:
    src = HERE.parent / "src"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(src), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, str(SCRIPT), str(out), hook, str(step)], capture_output=True,
                          text=True, env=env, timeout=300)


def _tensors(ckpt: dict, prefix: str = "") -> dict[str, torch.Tensor]:
    out: dict[str, torch.Tensor] = {}
    if isinstance(ckpt, torch.Tensor):
        out[prefix] = ckpt
    elif isinstance(ckpt, dict):
        for k, v in ckpt.items():
            out.update(_tensors(v, f"{prefix}/{k}"))
    elif isinstance(ckpt, (list, tuple)):
        for i, v in enumerate(ckpt):
            out.update(_tensors(v, f"{prefix}/{i}"))
    return out


def test_repeated_kills_resume_exactly(tmp_path: Path) -> None:
    unbroken = _run(tmp_path / "a")
    assert unbroken.returncode == 0, unbroken.stderr[-3000:]
    for hook, step in KILLS:
        r = _run(tmp_path / "b", hook, step)
        assert r.returncode == -signal.SIGKILL, (hook, step, r.returncode, r.stderr[-3000:])
    resumed = _run(tmp_path / "b")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    last_line = [r.stdout.strip().splitlines()[-1] for r in (unbroken, resumed)]
    assert last_line == ["global_step=18"] * 2

    a = load_training_checkpoint(tmp_path / "a" / "checkpoints" / "last.ckpt")
    b = load_training_checkpoint(tmp_path / "b" / "checkpoints" / "last.ckpt")
    assert a["global_step"] == b["global_step"] == 18 and a["epoch"] == b["epoch"]
    ta, tb = _tensors({k: a[k] for k in ("state_dict", "optimizer_states", "lr_schedulers")}), \
        _tensors({k: b[k] for k in ("state_dict", "optimizer_states", "lr_schedulers")})
    assert ta.keys() == tb.keys() and len(ta) > 10
    different = [k for k in ta if not torch.equal(ta[k], tb[k])]
    assert different == []
    assert a["loops"] == b["loops"]
    names_a = sorted(p.name for p in (tmp_path / "a" / "checkpoints").iterdir())
    names_b = sorted(p.name for p in (tmp_path / "b" / "checkpoints").iterdir())
    assert names_b == names_a and not any("-v1" in n for n in names_b), names_b
