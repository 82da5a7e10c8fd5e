"""Load test on loopback: N concurrent clients against a real uvicorn server with the tiny GraspSAM."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")
pytest.importorskip("httpx")

from PIL import Image

from graspsam.apps.server import create_app
from graspsam.inference.benchmark import server_load_test
from inference_standin import LiveServer

CLIENTS, REQUESTS = 6, 4  # bounded: 24 requests, each with a 60 s timeout


def test_concurrent_clients_all_answered() -> None:
    import torch

    from graspsam.inference.predictor import GraspPredictor
    from graspsam.modeling.registry import build_graspsam

    torch.manual_seed(0)
    app = create_app({"tiny": lambda: GraspPredictor(build_graspsam("graspsam_tiny_rein"))})
    img = np.random.default_rng(0).integers(0, 256, (96, 128, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    with LiveServer(app) as server:
        stats = server_load_test(
            server.url, buf.getvalue(), clients=CLIENTS, requests_per_client=REQUESTS, timeout_s=60
        )
        import httpx

        # The server is still healthy afterwards, and a bad request in the middle stays a 4xx.
        assert httpx.get(f"{server.url}/api/health", timeout=10).status_code == 200
        bad = httpx.post(f"{server.url}/api/predict", data={"prompts": "[]"}, timeout=10)
        assert bad.status_code == 422
    print("\nload test:", json.dumps({k: v for k, v in stats.items() if k != "errors"}))
    assert stats["requests"] == CLIENTS * REQUESTS
    assert stats["ok"] == stats["requests"], stats["errors"]
    assert stats["latency_ms"]["max"] < 60_000
