"""One prompt through the three front ends (graspsam predict, graspsam demo, POST /api/predict) gives
the same result dict, field by field: they share graspsam.inference.pipeline.predict_grasps."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from graspsam.apps.cli import main

ASSETS = Path(__file__).resolve().parents[1] / "src" / "graspsam" / "assets"
TOP_K = 3


def _scene() -> dict[str, Any]:
    return json.loads((ASSETS / "example_scene.json").read_text())


def _comparable(item: dict[str, Any]) -> dict[str, Any]:
    """A result dict without what differs from run to run (milliseconds) or is the demo's own label."""
    return {k: v for k, v in item.items() if k not in ("timings_ms", "object")}


def _via_demo(tmp_path: Path, rerank: bool) -> dict[str, Any]:
    report = tmp_path / "demo.json"
    args = ["demo", "--out", str(tmp_path / "demo"), "--top-k", str(TOP_K), "--json", str(report)]
    assert main([*args, "--rerank"] if rerank else args) == 0
    return json.loads(report.read_text())["results"][0]  # the first object's point prompt


def _via_predict(tmp_path: Path, rerank: bool) -> dict[str, Any]:
    meta = _scene()
    k = meta["intrinsics"]
    x, y = meta["objects"][0]["point"]
    report = tmp_path / "predict.json"
    args = ["predict", str(ASSETS / meta["image"]), "--point", f"{x},{y}",
            "--depth", str(ASSETS / meta["depth"]), "--depth-scale", str(meta["depth_scale"]),
            "--intrinsics", f"{k['fx']},{k['fy']},{k['cx']},{k['cy']}", "--top-k", str(TOP_K),
            "--out", str(tmp_path / "predict"), "--json", str(report)]
    assert main([*args, "--rerank"] if rerank else args) == 0
    return json.loads(report.read_text())["results"][0]


def _via_server(rerank: bool) -> dict[str, Any]:
    pytest.importorskip("fastapi")
    pytest.importorskip("httpx")
    from fastapi.testclient import TestClient

    from graspsam.apps.server import create_app

    meta = _scene()
    x, y = meta["objects"][0]["point"]
    files = {"image": ("scene.png", (ASSETS / meta["image"]).read_bytes(), "image/png"),
             "depth": ("depth.png", (ASSETS / meta["depth"]).read_bytes(), "image/png")}
    data = {"prompts": json.dumps([{"point_coords": [[x, y]], "point_labels": [1]}]),
            "intrinsics": json.dumps(meta["intrinsics"]), "depth_scale": str(meta["depth_scale"]),
            "top_k": str(TOP_K), "rerank": "true" if rerank else "false"}
    with TestClient(create_app("graspsam_default")) as client:
        r = client.post("/api/predict", files=files, data=data)
    assert r.status_code == 200, r.text
    return r.json()["results"][0]


@pytest.mark.parametrize("rerank", [False, True], ids=["plain", "reranked"])
def test_predict_demo_and_server_give_the_same_dict(tmp_path: Path, rerank: bool) -> None:
    demo = _comparable(_via_demo(tmp_path, rerank))
    predict = _comparable(_via_predict(tmp_path, rerank))
    server = _comparable(_via_server(rerank))
    assert sorted(demo) == sorted(predict) == sorted(server)
    assert {"grasps", "poses", "mask", "prompt", "mask_score"} <= set(demo)
    assert len(demo["grasps"]) == TOP_K and len(demo["poses"]) == TOP_K
    for field in sorted(demo):
        assert demo[field] == predict[field] == server[field], field


def test_pipeline_refuses_depth_of_another_size() -> None:
    from graspsam.inference import GraspPredictor, load_model
    from graspsam.inference.pipeline import predict_grasps

    meta = _scene()
    predictor = GraspPredictor(load_model("graspsam_tiny_rein"))
    predictor.set_image(np.zeros((64, 80, 3), np.uint8))
    with pytest.raises(ValueError, match=r"depth shape \[64, 64\] does not match the image \[64, 80\]"):
        predict_grasps(predictor, [{"point_coords": [[10, 10]]}], depth=np.ones((64, 64), np.float32),
                       intrinsics=meta["intrinsics"])
    with pytest.raises(ValueError, match="depth and intrinsics go together"):
        predict_grasps(predictor, [{"point_coords": [[10, 10]]}], depth=np.ones((64, 80), np.float32))


def test_predict_zoom_min_side_reaches_the_crop(tmp_path: Path, capsys) -> None:
    """``--zoom-min-side N`` sets the smallest zoom crop (the crop is at least N px on a side), and
    without ``--zoom`` it is a usage error that names what it needs."""
    meta = _scene()
    x, y = meta["objects"][0]["point"]
    base = ["predict", str(ASSETS / meta["image"]), "--point", f"{x},{y}", "--top-k", "1"]
    sides = {}
    for n in (64, 200):
        report = tmp_path / f"p{n}.json"
        assert main([*base, "--zoom", "1", "--zoom-min-side", str(n), "--out", str(tmp_path / f"o{n}"),
                     "--json", str(report)]) == 0
        x0, y0, x1, y1 = json.loads(report.read_text())["results"][0]["zoom_box"]
        sides[n] = min(x1 - x0, y1 - y0)
    assert sides[200] >= 200 > sides[64]
    capsys.readouterr()
    assert main([*base, "--zoom-min-side", "200", "--out", str(tmp_path / "bad")]) == 2
    assert "--zoom-min-side applies to the object zoom" in capsys.readouterr().err
