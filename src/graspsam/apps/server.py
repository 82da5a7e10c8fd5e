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

An image file's opaque alpha channel is dropped and 8-bit grey is replicated into RGB
(``graspsam.utils.images.image_file_to_rgb``); a transparent or 16-bit one is refused. Bad input
never gives a 500: not an image -> 400; wrong channels / dtype, bad prompt, prompt outside the image,
no prompt, text with no detection, numbers too large, JSON nested too deep -> 422; unknown model or
image_id -> 404; upload over the limit, or an image or ``.npy`` header declaring more pixels than the
limit -> 413; the text model or the rerank model unavailable -> 503. Every error answer has the same
body, ``{"detail": "<message>"}`` (FastAPI's own validation errors included), and each endpoint's
OpenAPI entry lists the statuses it returns.

Model calls are serialised with a lock per model (a predictor is not thread-safe); text prompts are
grounded to boxes outside that lock, so loading or running the text model never holds up point or
box prompts of other requests, and a text model that failed to load is remembered (later text
prompts fail at once with the same message). The encoded images are kept in an LRU cache per model,
keyed by the image bytes' SHA-256 and bounded in bytes (original image + embeddings).
"""

# No ``from __future__ import annotations`` here: FastAPI reads the endpoint annotations at runtime
# and the fastapi types are imported inside create_app (the server is an optional extra).
import hashlib
import io
import json
import re
import threading
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import numpy as np

from graspsam.utils.images import MAX_PIXELS

WEB_DIR = Path(__file__).resolve().parent / "web"
DEFAULT_MAX_UPLOAD = 20 * 1024 * 1024
DEFAULT_CACHE_BYTES = 512 * 1024 * 1024
# JSON form fields (prompts, intrinsics) are small: bounding their length, nesting and the digits of
# an integer keeps the parser and numpy from recursing or overflowing on a hostile value.
MAX_JSON_CHARS = 64 * 1024
MAX_JSON_DEPTH = 8
MAX_INT_DIGITS = 12
# What the JSON text fields hold (OpenAPI contentSchema: documentation of the string's content).
_XY = {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}
_PROMPT_SCHEMA = {
    "type": "object",
    "properties": {
        "point_coords": {"type": "array", "items": _XY, "minItems": 1, "description": "(x, y) pixels"},
        "point_labels": {"type": "array", "items": {"enum": [0, 1]}, "description": "1 fg, 0 bg"},
        "box": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4,
                "description": "x_min, y_min, x_max, y_max pixels"},
        "text": {"type": "string", "minLength": 1},
    },
    "additionalProperties": False,
    "minProperties": 1,
}
PROMPTS_SCHEMA = {"anyOf": [_PROMPT_SCHEMA, {"type": "array", "items": _PROMPT_SCHEMA, "minItems": 1,
                                             "maxItems": 64}]}
INTRINSICS_SCHEMA = {
    "anyOf": [
        {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4},
        {"type": "array", "items": {"type": "array", "items": {"type": "number"}, "minItems": 3,
                                    "maxItems": 3}, "minItems": 3, "maxItems": 3},
        {"type": "object", "required": ["fx", "fy", "cx", "cy"],
         "properties": {k: {"type": "number"} for k in ("fx", "fy", "cx", "cy")}},
    ]
}
# What the file fields take (any format PIL reads is decoded; these are the ones to send).
UPLOAD_MEDIA_TYPES = {
    "image": "image/png, image/jpeg, application/x-npy",
    "depth": "image/png, image/tiff, application/x-npy",
}
ERROR_STATUSES = {
    400: "the upload is not a readable image or array",
    404: "unknown model or image_id",
    413: "the request, an upload, or the pixels an image declares are over the limit",
    422: "invalid fields, prompts or intrinsics (the detail names the problem); or text prompts on a "
    "server whose text model is refused (pickle weights)",
    503: "the text model or the rerank model could not be loaded on this server",
}


class ApiError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


def decode_image(data: bytes, *, what: str = "image", max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Upload bytes -> array, the declared size checked before decoding. ``.npy`` arrays are returned
    as they are (8-bit grey replicated into RGB for the image); the rest is checked by the caller."""
    from graspsam.utils.images import check_declared_pixels, grey_to_rgb, image_file_to_rgb, load_npy_bytes

    if not data:
        raise ApiError(400, f"{what} upload is empty")
    if data[:6] == b"\x93NUMPY":
        try:
            array = load_npy_bytes(data, what, max_elements=3 * max_pixels)
        except ValueError as exc:
            raise ApiError(413 if "the limit is" in str(exc) else 400, str(exc)) from None
        return grey_to_rgb(array) if what == "image" else array
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():  # PIL's warning level is below our own limit, checked next
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(io.BytesIO(data))
        with im:
            try:
                check_declared_pixels(im.width, im.height, what, max_pixels)
            except ValueError as exc:
                raise ApiError(413, str(exc)) from None
            im.load()
            if what == "image":
                try:
                    return image_file_to_rgb(im, "image")
                except ValueError as exc:
                    raise ApiError(422, str(exc)) from None
            return np.asarray(im).copy()
    except ApiError:
        raise
    except Image.DecompressionBombError as exc:
        raise ApiError(413, f"{what} declares too many pixels: {exc}") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise ApiError(400, f"{what} is not a readable image file: {exc}") from None


def _explain_image(array: np.ndarray) -> np.ndarray:
    """Name the problem with an uploaded image in HTTP terms before the predictor sees it."""
    if array.ndim == 3 and array.shape[2] == 4:
        raise ApiError(422, "image has 4 channels (RGBA); send an RGB image without alpha")
    if array.ndim != 3 or array.shape[2] != 3:
        raise ApiError(422, f"image must be H x W x 3 RGB (or H x W grey), got shape {list(array.shape)}")
    if array.dtype != np.uint8:
        raise ApiError(422, f"image dtype is {array.dtype}; expected uint8 (8 bits per channel)")
    if array.shape[0] < 2 or array.shape[1] < 2:
        raise ApiError(422, f"image is too small: {array.shape[1]}x{array.shape[0]} pixels")
    return array


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')


def parse_json_field(text: str, what: str) -> Any:
    """A JSON form field, bounded before and while parsing: its length, its nesting depth and the
    digits of its integers (pixels and focal lengths need few), so that no value can make the parser
    recurse or numpy overflow. NaN and Infinity, which are not JSON, are refused."""
    if len(text) > MAX_JSON_CHARS:
        raise ApiError(422, f"{what} is {len(text)} characters long; the limit is {MAX_JSON_CHARS}")
    depth = deepest = 0
    for ch in _JSON_STRING.sub('""', text):
        if ch in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > MAX_JSON_DEPTH:
                    raise ApiError(422, f"{what} is nested more than {MAX_JSON_DEPTH} levels deep")
        elif ch in "]}":
            depth -= 1

    def bounded_int(digits: str) -> int:
        if len(digits.lstrip("-")) > MAX_INT_DIGITS:
            raise ApiError(422, f"{what} has an integer of {len(digits.lstrip('-'))} digits; numbers "
                                f"here have at most {MAX_INT_DIGITS}")
        return int(digits)

    def not_json(name: str) -> Any:
        raise ApiError(422, f"{what} is not valid JSON: {name} is not a JSON number")

    try:
        return json.loads(text, parse_int=bounded_int, parse_constant=not_json)
    except json.JSONDecodeError as exc:
        raise ApiError(422, f"{what} is not valid JSON: {exc}") from None


def parse_prompts(text: str | None) -> list[dict[str, Any]]:
    if text is None or not text.strip():
        raise ApiError(422, "no prompt: send 'prompts' as JSON, e.g. [{\"point_coords\": [[x, y]]}]")
    data = parse_json_field(text, "prompts")
    if isinstance(data, dict):
        data = [data]
    if not isinstance(data, list) or not all(isinstance(p, dict) for p in data):
        raise ApiError(422, "prompts must be a JSON object or a list of objects")
    if not data:
        raise ApiError(422, "no prompt: the prompts list is empty")
    if len(data) > 64:
        raise ApiError(422, f"too many prompts ({len(data)}); at most 64 per request")
    return data


def _state_bytes(state: Any) -> int:
    """Memory an encoded image holds: its original pixels, its depth and every feature tensor (the
    features are tensors, or dataclasses / lists / dicts of them)."""
    import dataclasses

    import torch

    total = 0
    seen: set[int] = set()
    stack: list[Any] = [state.image, state.depth, state.features, state.tta_features]
    while stack:
        item = stack.pop()
        if item is None or id(item) in seen:
            continue
        seen.add(id(item))
        if isinstance(item, np.ndarray):
            total += item.nbytes
        elif isinstance(item, torch.Tensor):
            total += item.element_size() * item.nelement()
        elif isinstance(item, (list, tuple)):
            stack.extend(item)
        elif isinstance(item, dict):
            stack.extend(item.values())
        elif dataclasses.is_dataclass(item):
            stack.extend(getattr(item, f.name) for f in dataclasses.fields(item))
    return total


class _ModelSlot:
    """One model's predictor, built on first use, with its lock and encoded-image cache."""

    def __init__(self, name: str, source: Any, cache_bytes: int) -> None:
        self.name = name
        self.source = source
        self.lock = threading.Lock()
        self.cache: OrderedDict[str, tuple[Any, int]] = OrderedDict()
        self.cache_bytes = cache_bytes
        self._predictor: Any = None

    @property
    def cached_bytes(self) -> int:
        return sum(n for _, n in self.cache.values())

    def predictor(self) -> Any:
        # Called with self.lock held.
        if self._predictor is None:
            from graspsam.inference.loading import load_model
            from graspsam.inference.predictor import GraspPredictor

            src = self.source
            if isinstance(src, GraspPredictor):
                self._predictor = src
            elif callable(src) and not isinstance(src, (str, Path)):
                self._predictor = src()
            else:
                self._predictor = GraspPredictor(load_model(src))
        return self._predictor

    def cached(self, key: str) -> Any:
        """The encoded image under ``key`` (marked as recently used), or None. Lock held."""
        entry = self.cache.get(key)
        if entry is None:
            return None
        self.cache.move_to_end(key)
        return entry[0]

    def encode(self, key: str, image: np.ndarray, depth: np.ndarray | None = None) -> tuple[Any, float]:
        """Set the image on the predictor (from the cache if seen). Lock held. Returns (state, ms)."""
        pred = self.predictor()
        state = self.cached(key)
        if state is not None and depth is None:
            pred.set_image_state(state)
            return state, 0.0
        t0 = time.perf_counter()
        pred.set_image(image, depth=depth)
        state = pred.image_state
        self.cache.pop(key, None)
        self.cache[key] = (state, _state_bytes(state))
        # Oldest first; the image just encoded stays even when it alone is over the budget, so that
        # its image_id can be used at least once.
        while len(self.cache) > 1 and self.cached_bytes > self.cache_bytes:
            self.cache.popitem(last=False)
        return state, (time.perf_counter() - t0) * 1e3


def _ground_prompts(
    detector: Any, image: np.ndarray, prompts: list[dict[str, Any]], all_objects: bool
) -> list[dict[str, Any]]:
    """Text prompts replaced by the boxes the text model finds (the best one, or every one with
    ``all_objects``), in the predictor's own form: a box prompt whose ``meta`` names the detection."""
    from graspsam.inference.language import NoObjectDetected, normalize_caption

    out: list[dict[str, Any]] = []
    for p in prompts:
        if "text" not in p:
            out.append(p)
            continue
        if set(p) - {"text"}:
            raise ApiError(422, "a text prompt cannot be combined with points or a box")
        normalize_caption(p["text"])  # a PromptError (422) for an empty or non-string text
        found = detector(image, p["text"])
        if len(found) == 0:
            what = "the prompt" if all_objects else "the text prompt"
            raise NoObjectDetected(f"no object detected for {what} {p['text']!r}")
        for i in range(len(found) if all_objects else 1):
            meta = {"text": found.text, "score": float(found.scores[i]), "label": found.labels[i]}
            out.append({"box": found.boxes[i].tolist(), "meta": meta})
    return out


def create_app(
    models: dict[str, Any] | list[str] | str = "graspsam_default",
    *,
    default_model: str | None = None,
    max_upload_bytes: int = DEFAULT_MAX_UPLOAD,
    cache_bytes: int = DEFAULT_CACHE_BYTES,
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
        cache_bytes: memory for encoded images per model (original pixels + embeddings); the least
            recently used are dropped first.
        text_detector / text_detector_factory: the text grounder for ``text`` prompts (the factory is
            called once, on the first text prompt); without either, text prompts load Grounding DINO's
            default weights, which fails with a clear 503 when they are not available offline. A
            failed load is remembered: later text prompts get the same 503 without a new attempt.
        outcome_model: the grasp-outcome model of ``rerank=true`` requests (a bundled name, a file or a
            ``GraspOutcomeNet``), loaded on the first such request.
    """
    from fastapi import FastAPI, File, Form, Request, UploadFile
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import FileResponse, JSONResponse
    from pydantic import BaseModel

    from graspsam.inference.language import GroundingDINO, LanguageModelUnavailable, PickleWeightsRefused

    if isinstance(models, str):
        models = [models]
    if isinstance(models, list):
        models = {str(Path(m).name) if Path(m).exists() else str(m): m for m in models}
    if not models:
        raise ValueError("create_app needs at least one model")
    if cache_bytes < 0:
        raise ValueError(f"cache_bytes must be >= 0, got {cache_bytes}")
    default = default_model or next(iter(models))
    if default not in models:
        raise ValueError(f"default_model {default!r} is not among {sorted(models)}")
    if text_detector_factory is None and text_detector is None:
        text_detector_factory = GroundingDINO
    detector_box: dict[str, Any] = {"value": text_detector, "error": None}
    detector_lock = threading.Lock()  # loading the text model
    detector_run_lock = threading.Lock()  # running it (one model object, not thread-safe)
    reranker_lock = threading.Lock()
    reranker_box: dict[str, Any] = {"value": None}

    def get_reranker() -> Any:
        from graspsam.inference.reranker import GraspReranker

        with reranker_lock:
            if reranker_box["value"] is None:
                try:
                    reranker_box["value"] = GraspReranker(outcome_model)
                except (ValueError, OSError) as exc:  # a server set up with a missing or bad file
                    raise ApiError(503, f"the grasp-outcome model for rerank could not be loaded: "
                                        f"{exc}") from None
            return reranker_box["value"]

    def get_text_detector() -> Any:
        # Never called with a model lock held: a slow or failing load must not stall point prompts.
        with detector_lock:
            if detector_box["value"] is None:
                if detector_box["error"] is not None:
                    raise ApiError(*detector_box["error"])
                try:
                    detector_box["value"] = text_detector_factory()
                except (LanguageModelUnavailable, OSError, ValueError) as exc:
                    # A pickle-only folder is refused as such (422: this server will never take text
                    # prompts); a model that could not be fetched is 503. Either way, remembered.
                    status = 422 if isinstance(exc, PickleWeightsRefused) else 503
                    detector_box["error"] = (status, f"text prompts are unavailable on this server: {exc}")
                    raise ApiError(*detector_box["error"]) from None
            return detector_box["value"]

    slots = {name: _ModelSlot(name, spec, cache_bytes) for name, spec in models.items()}

    class Error(BaseModel):
        """Every error answer: a message that names the problem."""

        detail: str

    def errors(*statuses: int) -> dict[int | str, dict[str, Any]]:
        return {s: {"model": Error, "description": ERROR_STATUSES[s]} for s in statuses}

    app = FastAPI(
        title="graspsam",
        version=_version(),
        description="Prompt-driven grasp detection (GraspSAM). Coordinates are original image pixels "
        "(x = column, y = row); angles radians CCW on screen; widths pixels. Every error answer is "
        '{"detail": "<message>"}.',
    )

    app.add_middleware(_BodyLimit, max_bytes=max_upload_bytes)

    @app.exception_handler(ApiError)
    async def _api_error(_request: Request, exc: ApiError) -> JSONResponse:
        return JSONResponse(status_code=exc.status, content={"detail": exc.message})

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's own checks (types, ranges) answered in the one error model, as a sentence.
        parts = []
        for err in exc.errors():
            where = ".".join(str(x) for x in err.get("loc", ()) if x not in ("body", "query"))
            parts.append(f"{where}: {err.get('msg', 'invalid')}" if where else str(err.get("msg", "invalid")))
        return JSONResponse(status_code=422, content={"detail": "; ".join(parts) or "invalid request"})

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

    def model_errors(fn: Callable[[], Any]) -> Any:
        from graspsam.inference.loading import ModelNotFoundError
        from graspsam.structures.prompts import PromptError

        try:
            return fn()
        except ApiError:
            raise
        except ModelNotFoundError as exc:
            raise ApiError(404, str(exc)) from None
        except LanguageModelUnavailable as exc:
            raise ApiError(503, str(exc)) from None
        except (PromptError, ValueError, TypeError, OverflowError) as exc:
            raise ApiError(422, str(exc)) from None

    def run_model(slot: _ModelSlot, fn: Callable[[Any], Any]) -> Any:
        def locked() -> Any:
            with slot.lock:
                return fn(slot)

        return model_errors(locked)

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(WEB_DIR / "index.html", media_type="text/html")

    @app.get("/api/health", summary="liveness")
    def health() -> dict[str, Any]:
        return {"status": "ok", "version": _version()}

    @app.get("/api/models", summary="models this server can run")
    def list_models() -> dict[str, Any]:
        return {"models": sorted(slots), "default": default, "max_upload_bytes": max_upload_bytes}

    @app.post(
        "/api/images",
        summary="upload and encode an image once; returns its image_id",
        responses=errors(400, 404, 413, 422),
    )
    def upload_image(
        image: Annotated[
            UploadFile, File(description="PNG/JPEG/... RGB or 8-bit grey image, or .npy HW / HWC uint8 array")
        ],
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

    @app.post(
        "/api/predict",
        summary="grasps for prompts on an image (upload or image_id)",
        responses=errors(400, 404, 413, 422, 503),
    )
    def predict(
        prompts: Annotated[
            str | None,
            Form(description='JSON prompt or list, e.g. [{"point_coords": [[x, y]], "point_labels": [1]}] '
                 "(required unless all_objects is true)"),
        ] = None,
        image: Annotated[
            UploadFile | None, File(description="RGB or 8-bit grey image file (required unless image_id)")
        ] = None,
        image_id: Annotated[
            str | None, Form(description="id from POST /api/images (required unless image)")
        ] = None,
        top_k: Annotated[int, Form(ge=1, le=50, description="grasps per prompt")] = 1,
        model: Annotated[str | None, Form(description="model name")] = None,
        include_mask: Annotated[bool, Form(description="include the run-length-encoded mask")] = True,
        depth: Annotated[
            UploadFile | None,
            File(description="depth image (.npy / 16-bit PNG / TIFF) for poses (needs intrinsics)"),
        ] = None,
        depth_scale: Annotated[
            float | None, Form(gt=0, le=1e6, description="metres per depth unit")
        ] = None,
        intrinsics: Annotated[
            str | None,
            Form(description="JSON: [fx, fy, cx, cy], K (3x3) or {fx, fy, cx, cy} (needs depth)"),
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
            k = parse_json_field(intrinsics, "intrinsics")
            from graspsam.inference.poses import CameraIntrinsics

            k = model_errors(lambda: CameraIntrinsics.from_any(k))
        elif intrinsics is not None:
            raise ApiError(422, "intrinsics given without a depth image")
        if rerank and depth_array is None:
            raise ApiError(422, "rerank needs a depth image and the intrinsics (the outcome model reads "
                                "metric depth)")
        reranker = get_reranker() if rerank else None

        def unknown_image_id() -> ApiError:
            return ApiError(404, f"unknown image_id {key!r} (expired from the cache?); upload the image "
                                 "again")

        if any("text" in p for p in prompt_list):
            # Grounded here, outside the model's lock: the text model's load (seconds, or a failure)
            # and its run never hold up other requests' point and box prompts.
            source = array
            if source is None:
                with slot.lock:
                    state = slot.cached(key)
                if state is None:
                    raise unknown_image_id()
                source = state.image
            detector = get_text_detector()

            def ground() -> list[dict[str, Any]]:
                with detector_run_lock:
                    return _ground_prompts(detector, source, prompt_list, all_objects)

            prompt_list = model_errors(ground)

        def job(s: _ModelSlot) -> dict[str, Any]:
            t0 = time.perf_counter()
            if array is None:
                state = s.cached(key)
                if state is None:
                    raise unknown_image_id()
                s.predictor().set_image_state(state)
                encode_ms = 0.0
            else:
                _, encode_ms = s.encode(key, array)
            pred = s.predictor()
            asked = top_k
            if reranker is not None:
                from graspsam.inference.reranker import detector_top_k

                asked = detector_top_k(top_k)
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

    def openapi() -> dict[str, Any]:
        # What FastAPI cannot say from the signatures: which fields go together.
        if app.openapi_schema is None:
            from fastapi.openapi.utils import get_openapi

            schema = get_openapi(title=app.title, version=app.version, description=app.description,
                                 routes=app.routes)
            body = schema["components"]["schemas"]["Body_predict_api_predict_post"]
            body["allOf"] = [
                {"anyOf": [{"required": ["image"]}, {"required": ["image_id"]}]},
                {"anyOf": [{"required": ["prompts"]},
                           {"required": ["all_objects"], "properties": {"all_objects": {"const": True}}}]},
                {"anyOf": [{"properties": {"rerank": {"const": False}}}, {"required": ["depth"]}]},
            ]
            body["dependentRequired"] = {"depth": ["intrinsics"], "intrinsics": ["depth"]}
            for name, component in schema["components"]["schemas"].items():
                if name.startswith("Body_"):  # a form field is sent or not; it is never null
                    for prop in component["properties"].values():
                        options = [o for o in prop.pop("anyOf", []) if o.get("type") != "null"]
                        if len(options) == 1:
                            prop.update(options[0])
                        elif options:
                            prop["anyOf"] = options
                if "model" in component["properties"]:
                    component["properties"]["model"]["enum"] = sorted(slots)
            predict_fields = body["properties"]
            predict_fields["prompts"].update(contentMediaType="application/json",
                                             contentSchema=PROMPTS_SCHEMA)
            predict_fields["intrinsics"].update(contentMediaType="application/json",
                                                contentSchema=INTRINSICS_SCHEMA)
            for path, files in (("/api/images", ("image",)), ("/api/predict", ("image", "depth"))):
                form = schema["paths"][path]["post"]["requestBody"]["content"]["multipart/form-data"]
                form["encoding"] = {f: {"contentType": UPLOAD_MEDIA_TYPES[f]} for f in files}
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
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
