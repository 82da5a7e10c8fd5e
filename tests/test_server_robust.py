"""The HTTP API under hostile or unusual input: declared sizes, huge numbers, deep JSON, one error model,
grey images, a cache bounded in bytes, and text prompts that fail or stall without holding up others."""

from __future__ import annotations

import io
import json
import threading
import time

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx")

from fastapi.testclient import TestClient
from PIL import Image

from graspsam.apps.server import ModelSlot, create_app
from graspsam.inference.language import LanguageModelUnavailable, TextDetections
from graspsam.inference.predictor import GraspPredictor
from inference_standin import LiveServer, StandInGraspSAM

H, W = 60, 80
IMAGE = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
BIG_INT = "1" + "0" * 400
POINT = [{"point_coords": [[40, 30]], "point_labels": [1]}]


def _png(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def _npy_declaring(shape: tuple[int, ...]) -> bytes:
    """A ~130-byte .npy whose header declares ``shape`` (uint8) but holds 12 bytes of data."""
    small = _npy(np.zeros((2, 2, 3), np.uint8))
    return small.replace(b"(2, 2, 3)", str(shape).encode())


def _app(**kwargs: object):
    return create_app({"s": lambda: GraspPredictor(StandInGraspSAM())}, **kwargs)


@pytest.fixture(scope="module")
def client() -> TestClient:
    with TestClient(_app(), raise_server_exceptions=False) as c:
        yield c


def _predict(client: TestClient, prompts: object, files: dict | None = None, **data: object):
    files = files if files is not None else {"image": ("x.png", _png(IMAGE), "image/png")}
    form = {k: str(v) for k, v in data.items()}
    if prompts is not None:
        form["prompts"] = prompts if isinstance(prompts, str) else json.dumps(prompts)
    return client.post("/api/predict", data=form, files=files)


def _depth_files(depth_bytes: bytes, name: str = "d.npy") -> dict:
    return {"image": ("x.png", _png(IMAGE), "image/png"), "depth": (name, depth_bytes, "a/b")}


@pytest.mark.parametrize("what", ["image", "depth"])
def test_npy_header_declaring_a_huge_array_is_refused_unread(client: TestClient, what: str) -> None:
    bomb = _npy_declaring((200000, 200000, 3))  # 120 GB declared in a ~130-byte upload
    assert len(bomb) < 200
    files = _depth_files(bomb) if what == "depth" else {"image": ("x.npy", bomb, "application/octet-stream")}
    r = _predict(client, POINT, files=files, intrinsics="[100, 100, 40, 30]")
    assert r.status_code == 413, r.text
    assert "declares shape [200000, 200000, 3]" in r.json()["detail"] and what in r.json()["detail"]
    # A declared shape within the limit but larger than the bytes sent is a 400, also unread.
    short = _npy_declaring((1000, 1000, 3))
    files = _depth_files(short) if what == "depth" else {"image": ("x.npy", short, "a/b")}
    r = _predict(client, POINT, files=files, intrinsics="[100, 100, 40, 30]")
    assert r.status_code == 400 and "holds only" in r.json()["detail"], r.text


@pytest.mark.parametrize("side", [10000, 20000])
def test_png_header_declaring_too_many_pixels_is_413(client: TestClient, side: int) -> None:
    # A 1-bit PNG: a few kB on the wire, 100 M / 400 M pixels once decoded (the second is over PIL's
    # own bomb limit too).
    buf = io.BytesIO()
    Image.new("1", (side, side)).save(buf, format="PNG")
    assert len(buf.getvalue()) < 150_000
    r = _predict(client, POINT, files={"image": ("bomb.png", buf.getvalue(), "image/png")})
    assert r.status_code == 413 and "pixels" in r.json()["detail"], r.text


@pytest.mark.parametrize(
    "prompts",
    [
        f'[{{"point_coords": [[{BIG_INT}, 1]]}}]',
        f'[{{"box": [{BIG_INT}, 1, 2, 2]}}]',
        f'[{{"point_coords": [[1, 1]], "point_labels": [{BIG_INT}]}}]',
        f'[{{"point_coords": [[-{BIG_INT}, 1]]}}]',
    ],
)
def test_huge_integers_in_prompts_are_422(client: TestClient, prompts: str) -> None:
    r = _predict(client, prompts)
    assert r.status_code == 422, r.text
    assert "401 digits" in r.json()["detail"]


def test_huge_numbers_and_deep_json_in_intrinsics_are_422(client: TestClient) -> None:
    files = _depth_files(_png(np.full((H, W), 700, np.uint16)), "d.png")
    for intrinsics, message in [
        (f"[{BIG_INT}, 1, 1, 1]", "401 digits"),
        (f'{{"fx": {BIG_INT}, "fy": 1, "cx": 1, "cy": 1}}', "401 digits"),
        ("[" * 3000 + "]" * 3000, "nested more than"),
        ("[1e400, 1, 1, 1]", "finite"),
        ('["a", "b", "c", "d"]', "could not convert"),
    ]:
        r = _predict(client, POINT, files=files, intrinsics=intrinsics)
        assert r.status_code == 422, (intrinsics[:40], r.text)
        assert message in r.json()["detail"], r.text


@pytest.mark.parametrize(
    "prompts",
    ["[" * 3000 + "]" * 3000, '{"point_coords": ' + "[" * 2500 + "]" * 2500 + "}", "[" * 100_000],
)
def test_deeply_nested_prompts_are_422(client: TestClient, prompts: str) -> None:
    r = _predict(client, prompts)
    assert r.status_code == 422, r.text
    assert "nested more than" in r.json()["detail"] or "characters long" in r.json()["detail"]


def test_brackets_inside_strings_do_not_count_as_nesting(client: TestClient) -> None:
    r = _predict(client, [{"point_coords": [[40, 30]], "meta": {"note": "[[[[[[[[[[[[[[[[[[[[[[[["}}])
    assert r.status_code == 200, r.text


def test_every_error_has_the_one_model(client: TestClient) -> None:
    cases = [
        _predict(client, POINT, top_k=0),  # FastAPI's own validation
        _predict(client, POINT, top_k="many"),
        _predict(client, POINT, depth_scale="-1"),
        _predict(client, "[]"),
        _predict(client, POINT, files={"image": ("x.txt", b"not an image", "text/plain")}),
        _predict(client, POINT, model="nope"),
        client.post("/api/images", data={"model": "s"}),  # the required file missing
        client.get("/api/nothing-here"),
        client.put("/api/predict"),
    ]
    for r in cases:
        assert r.status_code >= 400
        body = r.json()
        assert set(body) == {"detail"} and isinstance(body["detail"], str) and body["detail"], r.text
    assert "top_k" in cases[0].json()["detail"] and "greater than or equal to 1" in cases[0].json()["detail"]


def test_openapi_declares_the_error_model_and_what_is_required(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    components = schema["components"]["schemas"]
    assert components["Error"]["required"] == ["detail"]
    assert "HTTPValidationError" not in components
    for path, statuses in {"/api/images": {"400", "404", "413", "422"},
                           "/api/predict": {"400", "404", "413", "422", "503"}}.items():
        responses = schema["paths"][path]["post"]["responses"]
        assert set(responses) == {"200"} | statuses, (path, set(responses))
        for status in statuses:
            ref = responses[status]["content"]["application/json"]["schema"]["$ref"]
            assert ref.endswith("/Error"), (path, status, ref)
    body = components["Body_predict_api_predict_post"]
    rules = json.dumps(body["allOf"])
    assert '{"required": ["image"]}, {"required": ["image_id"]}' in rules
    assert '{"required": ["prompts"]}' in rules
    assert components["Body_upload_image_api_images_post"]["required"] == ["image"]
    assert body["dependentRequired"] == {"depth": ["intrinsics"], "intrinsics": ["depth"]}
    assert body["properties"]["model"] == {**body["properties"]["model"], "type": "string", "enum": ["s"]}
    assert "anyOf" not in body["properties"]["image_id"]  # a form field is sent or not, never null
    form = schema["paths"]["/api/predict"]["post"]["requestBody"]["content"]["multipart/form-data"]
    assert "image/png" in form["encoding"]["image"]["contentType"]


def test_grey_images_are_accepted_with_channels_replicated(client: TestClient) -> None:
    grey = IMAGE[..., 1].copy()
    rgb = np.repeat(grey[..., None], 3, axis=2)

    def answer(files: dict) -> list:
        r = _predict(client, POINT, files=files)
        assert r.status_code == 200, r.text
        return [{k: v for k, v in res.items() if k != "timings_ms"} for res in r.json()["results"]]

    expected = answer({"image": ("x.png", _png(rgb), "image/png")})
    assert answer({"image": ("g.png", _png(grey), "image/png")}) == expected
    assert answer({"image": ("g.npy", _npy(grey), "application/octet-stream")}) == expected
    r = client.post("/api/images", files={"image": ("g.png", _png(grey), "image/png")})
    assert r.status_code == 200 and (r.json()["width"], r.json()["height"]) == (W, H), r.text


def test_image_cache_is_bounded_in_bytes() -> None:
    slot = ModelSlot("s", lambda: GraspPredictor(StandInGraspSAM()), cache_bytes=0)
    big = np.random.default_rng(1).integers(0, 256, (600, 800, 3), dtype=np.uint8)  # 1.44 MB each
    with slot.lock:
        slot.encode("a", big)
        one = slot.cached_bytes
    assert one >= big.nbytes  # the original pixels are counted, as well as the embedding
    slot = ModelSlot("s", lambda: GraspPredictor(StandInGraspSAM()), cache_bytes=int(2.5 * one))
    with slot.lock:
        for i in range(6):
            slot.encode(str(i), np.roll(big, i, axis=0))
            assert slot.cached_bytes <= 2.5 * one
        assert list(slot.cache) == ["4", "5"]  # least recently used dropped first

    app = _app(cache_bytes=int(2.5 * one))
    with TestClient(app) as c:
        ids = []
        for i in range(4):
            up = c.post("/api/images", files={"image": ("x.npy", _npy(np.roll(big, i, axis=0)), "a/b")})
            assert up.status_code == 200, up.text
            ids.append(up.json()["image_id"])
        assert _predict(c, POINT, files={}, image_id=ids[-1]).status_code == 200
        old = _predict(c, POINT, files={}, image_id=ids[0])
        assert old.status_code == 404 and "upload the image again" in old.json()["detail"]


class _CountingFailure:
    def __init__(self) -> None:
        self.calls = 0

    def __call__(self) -> object:
        self.calls += 1
        raise LanguageModelUnavailable("cannot load Grounding DINO: the hub could not be reached")


@pytest.mark.parametrize("given", [True, False])
def test_a_text_model_that_fails_to_load_is_tried_once(monkeypatch, given: bool) -> None:
    factory = _CountingFailure()
    if not given:  # the server's default: Grounding DINO's default weights
        monkeypatch.setattr("graspsam.inference.language.GroundingDINO", factory)
    with TestClient(_app(text_detector_factory=factory) if given else _app()) as c:
        for _ in range(3):
            r = _predict(c, [{"text": "a mug"}])
            assert r.status_code == 503 and "hub could not be reached" in r.json()["detail"], r.text
        assert _predict(c, POINT).status_code == 200
    assert factory.calls == 1


class _Box:
    """A text grounder that finds one fixed box."""

    def __call__(self, image: np.ndarray, text: str) -> TextDetections:
        box = np.array([[10, 10, 50, 40]], np.float32)
        return TextDetections(box, np.array([0.9], np.float32), [text], text)


@pytest.mark.parametrize("given", [True, False])
def test_a_slow_text_model_does_not_hold_up_point_prompts(monkeypatch, given: bool) -> None:
    import httpx

    release = threading.Event()
    started = threading.Event()

    def slow_factory(*args: object, **kwargs: object) -> _Box:
        started.set()
        release.wait(30)  # a hub that takes its time to answer
        return _Box()

    if not given:  # the server's default: Grounding DINO's default weights, loaded on first use
        monkeypatch.setattr("graspsam.inference.language.GroundingDINO", slow_factory)
    app = _app(text_detector_factory=slow_factory) if given else _app()
    text_answer: dict = {}
    with LiveServer(app) as server:
        files = {"image": ("x.png", _png(IMAGE), "image/png")}

        def text_request() -> None:
            text_answer["r"] = httpx.post(f"{server.url}/api/predict", files=files,
                                          data={"prompts": json.dumps([{"text": "mug"}])}, timeout=60)

        t = threading.Thread(target=text_request)
        t.start()
        try:
            assert started.wait(20)
            t0 = time.perf_counter()
            r = httpx.post(f"{server.url}/api/predict", files=files, data={"prompts": json.dumps(POINT)},
                           timeout=20)
            waited = time.perf_counter() - t0
            assert r.status_code == 200, r.text
            assert waited < 10 and "r" not in text_answer  # answered while the text model still loads
        finally:
            release.set()
            t.join(60)
    assert text_answer["r"].status_code == 200, text_answer["r"].text
    res = text_answer["r"].json()["results"][0]
    assert res["prompt"]["kind"] == "box" and res["detection"]["text"] == "mug"


def test_pickle_only_grounding_folder_is_refused_with_4xx(tmp_path) -> None:
    pytest.importorskip("transformers")
    import torch

    from graspsam.inference.language import GroundingDINO, PickleWeightsRefused

    (tmp_path / "config.json").write_text("{}")
    torch.save({"w": torch.zeros(1)}, tmp_path / "pytorch_model.bin")
    with pytest.raises(PickleWeightsRefused, match="only safetensors") as info:
        GroundingDINO(str(tmp_path))
    assert "weights_only" not in str(info.value)
    with TestClient(_app(text_detector_factory=lambda: GroundingDINO(str(tmp_path)))) as c:
        r = _predict(c, [{"text": "a mug"}])
        assert r.status_code == 422, r.text
        assert "only safetensors" in r.json()["detail"] and "weights_only" not in r.json()["detail"]
