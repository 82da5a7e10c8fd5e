"""HTTP API and web demo: upload an image with prompts, get grasps as JSON (FastAPI, ``[demo]`` extra).

Endpoints (OpenAPI schema at ``/openapi.json``, interactive docs at ``/docs``):

* ``GET /`` - the web page: click on the image, see the mask and grasps (works offline, no CDN).
* ``GET /api/health``, ``GET /api/models``.
* ``POST /api/images`` - multipart ``image`` (PNG/JPEG/... or ``.npy`` HWC uint8) [+ ``model``]:
  encodes once and returns an ``image_id``; later predictions on it skip the encoder.
* ``POST /api/predict`` - multipart ``image`` or ``image_id``, ``prompts`` (JSON: one prompt or a
  list, SAM vocabulary ``point_coords``/``point_labels``/``box``/``text``, original pixels),
  ``top_k``, ``model``, optional ``depth`` file + ``intrinsics`` (+ ``depth_scale``) for 6-DoF poses;
  with those, ``rerank=true`` reorders the grasps by the bundled grasp-outcome model
  (:mod:`graspsam.inference.reranker`), the mask cut where the depth jumps.

An image file's opaque alpha channel is dropped (``graspsam.utils.images.image_file_to_rgb``); a
transparent or single-channel one is refused. Bad input never gives a 500: not an image -> 400;
wrong channels / dtype, bad prompt, prompt outside the image, no prompt, text with no detection ->
422; unknown model or image_id -> 404; upload over the limit -> 413. Model calls are serialised with
a lock (one predictor per model, not thread-safe), so the server keeps answering under concurrent
requests; the encoded images are kept in a small LRU cache keyed by the image bytes' SHA-256.
"""

# No ``from __future__ import annotations`` here: FastAPI reads the endpoint annotations at runtime
# and the fastapi types are imported inside create_app (the server is an optional extra).
import hashlib
import io
import json
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import numpy as np

WEB_DIR = Path(__file__).resolve().parent / "web"
DEFAULT_MAX_UPLOAD = 20 * 1024 * 1024
MAX_PIXELS = 50_000_000


class ApiError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


def decode_image(data: bytes, *, what: str = "image", max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Upload bytes -> array. ``.npy`` arrays are returned as-is (the predictor checks dtype/shape)."""
    if not data:
        raise ApiError(400, f"{what} upload is empty")
    if data[:6] == b"\x93NUMPY":
        try:
            return np.load(io.BytesIO(data), allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise ApiError(400, f"{what} is not a readable .npy array: {exc}") from None
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.width * im.height > max_pixels:
                raise ApiError(
                    413, f"{what} is {im.width}x{im.height} pixels; the limit is {max_pixels} pixels"
                )
            im.load()
            if what == "image":
                from graspsam.utils.images import image_file_to_rgb

                try:
                    return image_file_to_rgb(im, "image")
                except ValueError as exc:
                    raise ApiError(422, str(exc)) from None
            return np.asarray(im).copy()
    except ApiError:
        raise
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError, ValueError) as exc:
        raise ApiError(400, f"{what} is not a readable image file: {exc}") from None


def _explain_image(array: np.ndarray) -> np.ndarray:
    """Name the problem with an uploaded image in HTTP terms before the predictor sees it."""
    if array.ndim == 2:
        raise ApiError(422, f"image has 1 channel (greyscale, shape {list(array.shape)}); send an RGB image")
    if array.ndim == 3 and array.shape[2] == 4:
        raise ApiError(422, "image has 4 channels (RGBA); send an RGB image without alpha")
    if array.ndim != 3 or array.shape[2] != 3:
        raise ApiError(422, f"image must be H x W x 3 RGB, got shape {list(array.shape)}")
    if array.dtype != np.uint8:
        raise ApiError(422, f"image dtype is {array.dtype}; expected uint8 (8 bits per channel)")
    return array


def parse_prompts(text: str | None) -> list[dict[str, Any]]:
    if text is None or not text.strip():
        raise ApiError(422, "no prompt: send 'prompts' as JSON, e.g. [{\"point_coords\": [[x, y]]}]")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ApiError(422, f"prompts is not valid JSON: {exc}") from None
    if isinstance(data, dict):
        data = [data]
    if not isinstance(data, list) or not all(isinstance(p, dict) for p in data):
        raise ApiError(422, "prompts must be a JSON object or a list of objects")
    if not data:
        raise ApiError(422, "no prompt: the prompts list is empty")
    if len(data) > 64:
        raise ApiError(422, f"too many prompts ({len(data)}); at most 64 per request")
    return data


class _ModelSlot:
    """One model's predictor, built on first use, with its lock and encoded-image cache."""

    def __init__(self, name: str, source: Any, cache_size: int, text_detector: Any) -> None:
        self.name = name
        self.source = source
        self.lock = threading.Lock()
        self.cache: OrderedDict[str, Any] = OrderedDict()
        self.cache_size = cache_size
        self.text_detector = text_detector
        self._predictor: Any = None

    def predictor(self) -> Any:
        # Called with self.lock held.
        if self._predictor is None:
            from graspsam.inference.predictor import GraspPredictor, load_model

            src = self.source
            if isinstance(src, GraspPredictor):
                self._predictor = src
            elif callable(src) and not isinstance(src, (str, Path)):
                self._predictor = src()
            else:
                self._predictor = GraspPredictor(load_model(src))
            if self.text_detector is not None and self._predictor.text_detector is None:
                self._predictor.text_detector = self.text_detector
        return self._predictor

    def encode(self, key: str, image: np.ndarray, depth: np.ndarray | None = None) -> tuple[Any, float]:
        """Set the image on the predictor (from the cache if seen). Lock held. Returns (state, ms)."""
        pred = self.predictor()
        state = self.cache.get(key)
        if state is not None and depth is None:
            self.cache.move_to_end(key)
            pred.set_image_state(state)
            return state, 0.0
        t0 = time.perf_counter()
        pred.set_image(image, depth=depth)
        state = pred.image_state
        self.cache[key] = state
        while len(self.cache) > self.cache_size:
            self.cache.popitem(last=False)
        return state, (time.perf_counter() - t0) * 1e3


def create_app(
    models: dict[str, Any] | list[str] | str = "graspsam_default",
    *,
    default_model: str | None = None,
    max_upload_bytes: int = DEFAULT_MAX_UPLOAD,
    cache_size: int = 8,
    text_detector: Any = None,
    text_detector_factory: Callable[[], Any] | None = None,
    outcome_model: Any = "grasp_outcome_default",
) -> Any:
    """The FastAPI app.

    Args:
        models: ``{name: spec}`` where spec is a checkpoint path / model name (loaded on first use), a
            ``GraspPredictor``, or a callable returning one; a list or a single name is also accepted.
        default_model: used when a request names no model (default: the first).
        max_upload_bytes: request bodies above this are refused with 413.
        cache_size: encoded images kept per model.
        text_detector / text_detector_factory: the text grounder for ``text`` prompts (the factory is
            called once, on the first text prompt); without either, text prompts load Grounding DINO's
            default weights, which fails with a clear 503 when they are not available offline.
        outcome_model: the grasp-outcome model of ``rerank=true`` requests (a bundled name, a file or a
            ``GraspOutcomeNet``), loaded on the first such request.
    """
    from fastapi import FastAPI, File, Form, Request, UploadFile
    from fastapi.responses import FileResponse, JSONResponse

    if isinstance(models, str):
        models = [models]
    if isinstance(models, list):
        models = {str(Path(m).name) if Path(m).exists() else str(m): m for m in models}
    if not models:
        raise ValueError("create_app needs at least one model")
    default = default_model or next(iter(models))
    if default not in models:
        raise ValueError(f"default_model {default!r} is not among {sorted(models)}")
    detector_box: dict[str, Any] = {"value": text_detector}
    detector_lock = threading.Lock()
    reranker_box: dict[str, Any] = {"value": None}

    def get_reranker() -> Any:
        from graspsam.inference.reranker import GraspReranker

        with detector_lock:
            if reranker_box["value"] is None:
                try:
                    reranker_box["value"] = GraspReranker(outcome_model)
                except (ValueError, OSError) as exc:  # a server set up with a missing or bad file
                    raise ApiError(503, f"the grasp-outcome model for rerank could not be loaded: "
                                        f"{exc}") from None
            return reranker_box["value"]

    def get_text_detector() -> Any:
        with detector_lock:
            if detector_box["value"] is None and text_detector_factory is not None:
                detector_box["value"] = text_detector_factory()
            return detector_box["value"]

    slots = {name: _ModelSlot(name, spec, cache_size, None) for name, spec in models.items()}

    app = FastAPI(
        title="graspsam",
        version=_version(),
        description="Prompt-driven grasp detection (GraspSAM). Coordinates are original image pixels "
        "(x = column, y = row); angles radians CCW on screen; widths pixels.",
    )

    app.add_middleware(_BodyLimit, max_bytes=max_upload_bytes)

    @app.exception_handler(ApiError)
    async def _api_error(_request: Request, exc: ApiError) -> JSONResponse:
        return JSONResponse(status_code=exc.status, content={"detail": exc.message})

    def slot_for(name: str | None) -> _ModelSlot:
        key = name or default
        if key not in slots:
            raise ApiError(404, f"unknown model {key!r}; available: {sorted(slots)}")
        return slots[key]

    def read_upload(upload: UploadFile | None, what: str) -> bytes | None:
        if upload is None:
            return None
        data = upload.file.read(max_upload_bytes + 1)
        if len(data) > max_upload_bytes:
            raise ApiError(413, f"{what} upload is larger than {max_upload_bytes} bytes")
        return data

    def run_model(slot: _ModelSlot, fn: Callable[[Any], Any]) -> Any:
        from graspsam.inference.language import LanguageModelUnavailable
        from graspsam.inference.predictor import ModelNotFoundError
        from graspsam.structures.prompts import PromptError

        try:
            with slot.lock:
                return fn(slot)
        except ApiError:
            raise
        except ModelNotFoundError as exc:
            raise ApiError(404, str(exc)) from None
        except LanguageModelUnavailable as exc:
            raise ApiError(503, str(exc)) from None
        except (PromptError, ValueError, TypeError) as exc:
            raise ApiError(422, str(exc)) from None

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(WEB_DIR / "index.html", media_type="text/html")

    @app.get("/api/health", summary="liveness")
    def health() -> dict[str, Any]:
        return {"status": "ok", "version": _version()}

    @app.get("/api/models", summary="models this server can run")
    def list_models() -> dict[str, Any]:
        return {"models": sorted(slots), "default": default, "max_upload_bytes": max_upload_bytes}

    @app.post("/api/images", summary="upload and encode an image once; returns its image_id")
    def upload_image(
        image: Annotated[UploadFile, File(description="PNG/JPEG/... RGB image, or .npy HWC uint8 array")],
        model: Annotated[str | None, Form(description="model name (default: the server's default)")] = None,
    ) -> dict[str, Any]:
        slot = slot_for(model)
        data = read_upload(image, "image")
        array = _explain_image(decode_image(data))
        key = hashlib.sha256(data).hexdigest()[:32]

        def job(s: _ModelSlot) -> dict[str, Any]:
            _, ms = s.encode(key, array)
            return {
                "image_id": key,
                "model": s.name,
                "width": int(array.shape[1]),
                "height": int(array.shape[0]),
                "encode_ms": ms,
                "cached": ms == 0.0,
            }

        return run_model(slot, job)

    @app.post("/api/predict", summary="grasps for prompts on an image (upload or image_id)")
    def predict(
        prompts: Annotated[
            str | None,
            Form(description='JSON prompt or list, e.g. [{"point_coords": [[x, y]], "point_labels": [1]}]'),
        ] = None,
        image: Annotated[UploadFile | None, File(description="RGB image file (or give image_id)")] = None,
        image_id: Annotated[str | None, Form(description="id from POST /api/images")] = None,
        top_k: Annotated[int, Form(ge=1, le=50, description="grasps per prompt")] = 1,
        model: Annotated[str | None, Form(description="model name")] = None,
        include_mask: Annotated[bool, Form(description="include the run-length-encoded mask")] = True,
        depth: Annotated[
            UploadFile | None, File(description="depth image (.npy / 16-bit PNG / TIFF) for poses")
        ] = None,
        depth_scale: Annotated[float | None, Form(gt=0, description="metres per depth unit")] = None,
        intrinsics: Annotated[
            str | None, Form(description="JSON: [fx, fy, cx, cy], K (3x3) or {fx, fy, cx, cy}")
        ] = None,
        all_objects: Annotated[
            bool,
            Form(
                description='category-agnostic: grasp every box found for "A rigid object." '
                "(or for the text of the single text prompt given)"
            ),
        ] = False,
        rerank: Annotated[
            bool,
            Form(description="rerank the grasps by the grasp-outcome model (needs depth and intrinsics)"),
        ] = False,
    ) -> dict[str, Any]:
        slot = slot_for(model)
        if all_objects:
            prompt_list = parse_prompts(prompts) if prompts else [{"text": "A rigid object."}]
            if len(prompt_list) != 1 or set(prompt_list[0]) != {"text"}:
                raise ApiError(422, "all_objects takes no prompt or exactly one text prompt")
        else:
            prompt_list = parse_prompts(prompts)
        if any("text" in p for p in prompt_list):
            det = get_text_detector()
            if det is not None:
                with slot.lock:
                    slot.text_detector = det
                    if slot._predictor is not None:
                        slot._predictor.text_detector = det
        data = read_upload(image, "image")
        if data is None and not image_id:
            raise ApiError(422, "no image: upload 'image' or pass an 'image_id' from /api/images")
        array = _explain_image(decode_image(data)) if data is not None else None
        key = hashlib.sha256(data).hexdigest()[:32] if data is not None else str(image_id)
        depth_array = None
        k = None
        depth_bytes = read_upload(depth, "depth")
        if depth_bytes is not None:
            if intrinsics is None:
                raise ApiError(422, "depth given without intrinsics: poses need both")
            depth_array = decode_image(depth_bytes, what="depth")
            try:
                k = json.loads(intrinsics)
            except json.JSONDecodeError as exc:
                raise ApiError(422, f"intrinsics is not valid JSON: {exc}") from None
        elif intrinsics is not None:
            raise ApiError(422, "intrinsics given without a depth image")
        if rerank and depth_array is None:
            raise ApiError(422, "rerank needs a depth image and the intrinsics (the outcome model reads "
                                "metric depth)")
        reranker = get_reranker() if rerank else None

        def job(s: _ModelSlot) -> dict[str, Any]:
            t0 = time.perf_counter()
            if array is None:
                state = s.cache.get(key)
                if state is None:
                    raise ApiError(
                        404, f"unknown image_id {key!r} (expired from the cache?); upload the image again"
                    )
                s.cache.move_to_end(key)
                s.predictor().set_image_state(state)
                encode_ms = 0.0
            else:
                _, encode_ms = s.encode(key, array)
            pred = s.predictor()
            asked = top_k
            if reranker is not None:
                from graspsam.inference.reranker import detector_top_k

                asked = detector_top_k(top_k)
            if all_objects:
                results = pred.predict_all_objects(text=prompt_list[0]["text"], top_k=asked)
            else:
                results = pred.predict_batch(prompt_list, top_k=asked)
            items = []
            for r in results:
                if depth_array is not None:
                    if depth_array.shape[:2] != tuple(r.image_size):
                        raise ApiError(
                            422,
                            f"depth shape {list(depth_array.shape)} does not match the image "
                            f"{list(r.image_size)}",
                        )
                    scale = depth_scale or (0.001 if np.issubdtype(depth_array.dtype, np.integer) else 1.0)
                    if reranker is not None:
                        from graspsam.inference.poses import depth_to_metres

                        r = reranker.rerank_result(r, depth_to_metres(depth_array, scale), k, top_k=top_k)
                    item = r.to_dict(include_mask=include_mask)
                    item["poses"] = [p.to_dict() for p in r.to_poses(depth_array, k, depth_scale=scale)]
                else:
                    item = r.to_dict(include_mask=include_mask)
                items.append(item)
            h, w = pred.image_state.original_size
            return {
                "image_id": key,
                "model": s.name,
                "reranked_by": None if reranker is None else reranker.name,
                "image_size": [h, w],
                "results": items,
                "timings_ms": {"encode": encode_ms, "total": (time.perf_counter() - t0) * 1e3},
            }

        return run_model(slot, job)

    return app


class _BodyLimit:
    """ASGI middleware: refuse bodies over ``max_bytes`` with 413, by header and while streaming."""

    def __init__(self, app: Any, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            await _send_413(send, self.max_bytes)
            return
        seen = 0
        too_big = False

        async def limited_receive() -> dict:
            nonlocal seen, too_big
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    too_big = True
                    raise _TooLarge
            return message

        try:
            await self.app(scope, limited_receive, send)
        except _TooLarge:
            await _send_413(send, self.max_bytes)


class _TooLarge(Exception):
    pass


async def _send_413(send: Callable, limit: int) -> None:
    body = json.dumps({"detail": f"request body is larger than the {limit}-byte limit"}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": 413,
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
        }
    )
    await send({"type": "http.response.body", "body": body})


def _version() -> str:
    from graspsam import __version__

    return __version__
