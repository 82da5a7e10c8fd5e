"""Lightning DDP with two CPU processes (gloo): both ranks end with the same weights on disjoint data."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("lightning")


def test_two_gloo_ranks_agree(tmp_path):
    script = Path(__file__).parent / "_ddp_train_script.py"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MASTER_ADDR": "127.0.0.1", "PL_DISABLE_FORK": "1"}
    env.pop("LOCAL_RANK", None)
    proc = subprocess.run(
        [sys.executable, str(script), str(tmp_path)], env=env, capture_output=True, text=True, timeout=240
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    r0 = json.loads((tmp_path / "rank0.json").read_text())
    r1 = json.loads((tmp_path / "rank1.json").read_text())
    assert r0["world"] == r1["world"] == 2
    assert r0["backend"] == "gloo"
    assert r0["weights"] == r1["weights"]  # gradients were all-reduced
    assert sorted(r0["seen"] + r1["seen"]) == list(range(8))  # each rank its own shard
    assert not set(r0["seen"]) & set(r1["seen"])
