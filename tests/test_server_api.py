"""The HTTP API through FastAPI's TestClient: every prompt type, poses, and every bad-input path (4xx)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx")

from fastapi.testclient import TestClient
from PIL import Image

from graspsam.apps.server import create_app
from graspsam.inference.predictor import GraspPredictor
from inference_standin import StandInGraspSAM

H, W = 100, 200


def _png(array: np.ndarray, mode: str | None = None) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array, mode=mode).save(buf, format="PNG")
    return buf.getvalue()


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


IMAGE = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def client() -> TestClient:
    app = create_app(
        {
            "standin": lambda: GraspPredictor(StandInGraspSAM()),
            "standin_eff": lambda: GraspPredictor(StandInGraspSAM(family="efficient_sam")),
        },
        max_upload_bytes=200_000,
    )
    with TestClient(app) as c:
        yield c


def _predict(client: TestClient, prompts: object, **fields: object):
    files = fields.pop("files", {"image": ("x.png", _png(IMAGE), "image/png")})
    data = {k: str(v) for k, v in fields.items()}
    if prompts is not None:
        data["prompts"] = prompts if isinstance(prompts, str) else json.dumps(prompts)
    return client.post("/api/predict", data=data, files=files)


def test_health_models_schema_page(client: TestClient) -> None:
    assert client.get("/api/health").json()["status"] == "ok"
    assert client.get("/api/models").json()["models"] == ["standin", "standin_eff"]
    schema = client.get("/openapi.json").json()
    assert {"/api/predict", "/api/images", "/api/models"} <= set(schema["paths"])
    page = client.get("/")
    assert page.status_code == 200 and "<canvas" in page.text
    assert "http://" not in page.text and "https://" not in page.text  # nothing fetched from outside


def test_opaque_rgba_upload_is_its_rgb(client: TestClient) -> None:
    # PNG screenshots carry an alpha channel that is opaque everywhere: the same image as its RGB.
    rgba = np.dstack([IMAGE, np.full((H, W), 255, np.uint8)])
    prompts = [{"point_coords": [[120, 40]], "point_labels": [1]}]
    r_rgba = _predict(client, prompts, files={"image": ("x.png", _png(rgba, "RGBA"), "image/png")})
    r_rgb = _predict(client, prompts)
    assert r_rgba.status_code == 200, r_rgba.text
    def without_timings(r):
        return [{k: v for k, v in res.items() if k != "timings_ms"} for res in r.json()["results"]]

    assert without_timings(r_rgba) == without_timings(r_rgb)


@pytest.mark.parametrize("model", ["standin", "standin_eff"])
def test_point_prompt_upload(client: TestClient, model: str) -> None:
    r = _predict(client, [{"point_coords": [[120, 40]], "point_labels": [1]}], model=model, top_k=2)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["image_size"] == [H, W] and body["model"] == model
    (res,) = body["results"]
    cx, cy = res["grasps"][0]["center"]
    assert abs(cx - 120) <= 13 and abs(cy - 40) <= 13  # within one map cell in original pixels
    assert res["mask"]["size"] == [H, W] and sum(res["mask"]["counts"]) == H * W


def test_image_id_flow_and_several_prompts(client: TestClient) -> None:
    up = client.post(
        "/api/images", files={"image": ("x.png", _png(IMAGE), "image/png")}, data={"model": "standin"}
    )
    assert up.status_code == 200, up.text
    image_id = up.json()["image_id"]
    again = client.post(
        "/api/images", files={"image": ("x.png", _png(IMAGE), "image/png")}, data={"model": "standin"}
    )
    assert again.json()["cached"] and again.json()["image_id"] == image_id
    prompts = [
        {"box": [20, 20, 60, 80]},
        {"point_coords": [[150, 50]]},
        {"point_coords": [[150, 50]], "box": [120, 20, 180, 80]},
    ]
    r = _predict(client, prompts, image_id=image_id, model="standin", files={})
    assert r.status_code == 200, r.text
    results = r.json()["results"]
    assert [x["prompt"]["kind"] for x in results] == ["box", "points", "mixed"]
    cx, cy = results[0]["grasps"][0]["center"]
    assert abs(cx - 40) <= 13 and abs(cy - 50) <= 13
    assert r.json()["timings_ms"]["encode"] == 0.0  # the cached embedding was used


def test_poses_with_depth(client: TestClient) -> None:
    depth = np.full((H, W), 700, np.uint16)  # millimetres
    files = {"image": ("x.png", _png(IMAGE), "image/png"), "depth": ("d.png", _png(depth), "image/png")}
    r = _predict(client, [{"point_coords": [[100, 50]]}], files=files, intrinsics="[300, 300, 99.5, 49.5]")
    assert r.status_code == 200, r.text
    pose = r.json()["results"][0]["poses"][0]
    assert pose["valid"] and pose["position"][2] == pytest.approx(0.7)
    assert len(pose["quaternion_xyzw"]) == 4
    r = _predict(client, [{"point_coords": [[100, 50]]}], files=files)
    assert r.status_code == 422 and "intrinsics" in r.json()["detail"]


@pytest.mark.parametrize(
    ("files", "status", "message"),
    [
        ({"image": ("x.txt", b"hello, not an image", "text/plain")}, 400, "not a readable image"),
        ({"image": ("x.png", b"", "image/png")}, 400, "empty"),
        ({"image": ("x.png", _png(np.zeros((H, W, 4), np.uint8), "RGBA"), "image/png")}, 422, "transparency"),
        (
            {"image": ("x.npy", _npy(np.zeros((H, W, 4), np.uint8)), "application/octet-stream")},
            422,
            "4 channels",
        ),
        ({"image": ("x.png", _png(np.zeros((H, W), np.uint16)), "image/png")}, 422, "16-bit"),
        (
            {"image": ("x.npy", _npy(np.zeros((50, 60, 3), np.float32)), "application/octet-stream")},
            422,
            "float32",
        ),
        (
            {"image": ("x.npy", _npy(np.zeros((50, 60, 2), np.uint8)), "application/octet-stream")},
            422,
            "H x W x 3",
        ),
        ({"image": ("x.npy", b"\x93NUMPY garbage", "application/octet-stream")}, 400, ".npy"),
        ({}, 422, "no image"),
    ],
)
def test_bad_images(client: TestClient, files: dict, status: int, message: str) -> None:
    r = _predict(client, [{"point_coords": [[10, 10]]}], files=files)
    assert r.status_code == status, r.text
    assert message in r.json()["detail"]


@pytest.mark.parametrize(
    ("prompts", "message"),
    [
        (None, "no prompt"),
        ("[]", "no prompt"),
        ("{not json", "not valid JSON"),
        ('"just a string"', "JSON object"),
        ([{"point_coords": [[500, 10]]}], "outside the 200x100 image"),
        ([{"box": [0, 0, 300, 50]}], "outside"),
        ([{"point_coords": [[1, 2, 3]]}], "shape"),
        ([{"point_coords": [[1, 2]], "point_labels": [7]}], "point_labels"),
        ([{"points": [[1, 2]]}], "unknown prompt keys"),
        ([{"box": [10, 10, 5, 5]}], "x_max >= x_min"),
        ([{}], "no prompt"),
    ],
)
def test_bad_prompts(client: TestClient, prompts: object, message: str) -> None:
    r = _predict(client, prompts)
    assert r.status_code == 422, r.text
    assert message in r.json()["detail"]


def test_unknown_model_image_id_and_bad_fields(client: TestClient) -> None:
    r = _predict(client, [{"point_coords": [[10, 10]]}], model="nope")
    assert r.status_code == 404 and "unknown model 'nope'" in r.json()["detail"]
    r = _predict(client, [{"point_coords": [[10, 10]]}], image_id="deadbeef", files={})
    assert r.status_code == 404 and "unknown image_id" in r.json()["detail"]
    r = _predict(client, [{"point_coords": [[10, 10]]}], top_k=0)
    assert r.status_code == 422  # FastAPI's own validation, still a 4xx with a message
    r = _predict(client, [{"point_coords": [[10, 10]]}], top_k="many")
    assert r.status_code == 422


def test_upload_too_large(client: TestClient) -> None:
    big = np.random.default_rng(1).integers(0, 256, (400, 400, 3), dtype=np.uint8)  # ~480 kB PNG
    r = _predict(client, [{"point_coords": [[10, 10]]}], files={"image": ("b.png", _png(big), "image/png")})
    assert r.status_code == 413 and "limit" in r.json()["detail"]
    assert client.get("/api/health").status_code == 200  # and the server is still fine


def test_text_prompts_with_tiny_grounding_dino() -> None:
    pytest.importorskip("transformers")
    from graspsam.inference.language import GroundingDINO
    from inference_standin import tiny_grounding_dino

    model, processor = tiny_grounding_dino()
    det = GroundingDINO(model=model, processor=processor, box_threshold=0.3, text_threshold=0.0, max_boxes=4)
    strict = GroundingDINO(model=model, processor=processor, box_threshold=1.0)
    app = create_app({"s": lambda: GraspPredictor(StandInGraspSAM())}, text_detector=det)
    app_none = create_app({"s": lambda: GraspPredictor(StandInGraspSAM())}, text_detector=strict)
    with TestClient(app) as c, TestClient(app_none) as c_none:
        r = _predict(c, [{"text": "red mug"}])
        assert r.status_code == 200, r.text
        res = r.json()["results"][0]
        assert res["prompt"]["kind"] == "box" and res["detection"]["text"] == "red mug."
        r = _predict(c, None, all_objects="true")
        assert r.status_code == 200, r.text
        assert 1 <= len(r.json()["results"]) <= 4
        r = _predict(c_none, None, all_objects="true")
        assert r.status_code == 422 and "no object detected" in r.json()["detail"]
        r = _predict(c, [{"point_coords": [[1, 1]]}], all_objects="true")
        assert r.status_code == 422


def test_rerank_needs_depth_and_reorders_by_the_outcome_model() -> None:
    from graspsam.modeling.grasp_outcome import GraspOutcomeConfig, GraspOutcomeNet

    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    app = create_app({"standin": lambda: GraspPredictor(StandInGraspSAM())},
                     outcome_model=GraspOutcomeNet(GraspOutcomeConfig(cells=16, width=4)))
    depth = np.full((H, W), 700, np.uint16)  # a table at 0.7 m ...
    depth[35:65, 80:120] = 650  # ... and a 5 cm box under the click
    files = {"image": ("x.png", _png(IMAGE), "image/png"), "depth": ("d.png", _png(depth), "image/png")}
    with TestClient(app) as c:
        r = _predict(c, [{"point_coords": [[100, 50]]}], files={"image": files["image"]}, rerank="true")
        assert r.status_code == 422 and "rerank needs a depth image" in r.json()["detail"]
        plain = _predict(c, [{"point_coords": [[100, 50]]}], files=files, intrinsics="[300, 300, 99.5, 49.5]",
                         top_k=3)
        r = _predict(c, [{"point_coords": [[100, 50]]}], files=files, intrinsics="[300, 300, 99.5, 49.5]",
                     top_k=3, rerank="true")
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["reranked_by"] == "GraspOutcomeNet" and plain.json()["reranked_by"] is None
        res = body["results"][0]
        assert len(res["grasps"]) == 3 and len(res["poses"]) == 3
        quality = [g["quality"] for g in res["grasps"]]
        assert quality == sorted(quality, reverse=True) and all(0.0 <= q <= 1.0 for q in quality)
        before = plain.json()["results"][0]["grasps"]
        assert [g["center"] for g in res["grasps"]] != [g["center"] for g in before]
        from graspsam.inference.results import rle_to_mask

        mask = rle_to_mask(res["mask"])
        assert mask.any() and all(mask[int(y), int(x)] for x, y in (g["center"] for g in res["grasps"]))
        bad = _predict(c, [{"point_coords": [[100, 50]]}], files=files, intrinsics="[0, 300, 99.5, 49.5]",
                       rerank="true")
        assert bad.status_code == 422 and "fx and fy must be positive" in bad.json()["detail"]
    broken = create_app({"standin": lambda: GraspPredictor(StandInGraspSAM())},
                        outcome_model="/nonexistent/outcome.safetensors")
    with TestClient(broken) as c:
        r = _predict(c, [{"point_coords": [[100, 50]]}], files=files, intrinsics="[300, 300, 99.5, 49.5]",
                     rerank="true")
        assert r.status_code == 503 and "could not be loaded" in r.json()["detail"]
        assert _predict(c, [{"point_coords": [[100, 50]]}], files=files,
                        intrinsics="[300, 300, 99.5, 49.5]").status_code == 200  # the rest still serves
