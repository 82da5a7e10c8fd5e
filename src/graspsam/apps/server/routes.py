"""The endpoints. Each reads the server's models and limits from ``request.app.state.graspsam`` (a
ServerState) through the ``State`` dependency; create_app puts it there."""

# No ``from __future__ import annotations`` here: FastAPI reads the endpoint annotations at runtime.
import hashlib
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, File, Form, Request, UploadFile
from fastapi.responses import FileResponse
from pydantic import BaseModel

from graspsam.apps.server.decoding import (
    ApiError,
    decode_image,
    explain_image,
    parse_json_field,
    parse_prompts,
)
from graspsam.apps.server.schema import ERROR_STATUSES
from graspsam.apps.server.slots import ModelSlot
from graspsam.apps.server.state import ServerState, model_errors, run_model
from graspsam.inference.pipeline import predict_grasps

WEB_DIR = Path(__file__).resolve().parents[1] / "web"


class Error(BaseModel):
    """Every error answer: a message that names the problem."""

    detail: str


def errors(*statuses: int) -> dict[int | str, dict[str, Any]]:
    return {s: {"model": Error, "description": ERROR_STATUSES[s]} for s in statuses}


def get_state(request: Request) -> ServerState:
    return request.app.state.graspsam


State = Annotated[ServerState, Depends(get_state)]
router = APIRouter()


def server_version() -> str:
    from graspsam import __version__

    return __version__


def image_key(data: bytes) -> str:
    """The image_id of an upload: its bytes' SHA-256 (shortened)."""
    return hashlib.sha256(data).hexdigest()[:32]


@router.get("/", include_in_schema=False)
def index() -> FileResponse:
    return FileResponse(WEB_DIR / "index.html", media_type="text/html")


@router.get("/api/health", summary="liveness")
def health() -> dict[str, Any]:
    return {"status": "ok", "version": server_version()}


@router.get("/api/models", summary="models this server can run")
def list_models(state: State) -> dict[str, Any]:
    return {"models": sorted(state.slots), "default": state.default,
            "max_upload_bytes": state.max_upload_bytes}


@router.post(
    "/api/images",
    summary="upload and encode an image once; returns its image_id",
    responses=errors(400, 404, 413, 422),
)
def upload_image(
    state: State,
    image: Annotated[
        UploadFile, File(description="PNG/JPEG/... RGB or 8-bit grey image, or .npy HW / HWC uint8 array")
    ],
    model: Annotated[str | None, Form(description="model name (default: the server's default)")] = None,
) -> dict[str, Any]:
    slot = state.slot_for(model)
    data = state.read_upload(image, "image")
    array = explain_image(decode_image(data))
    key = image_key(data)

    def job(s: ModelSlot) -> dict[str, Any]:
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


def _prompt_list(prompts: str | None, all_objects: bool) -> list[dict[str, Any]]:
    if not all_objects:
        return parse_prompts(prompts)
    prompt_list = parse_prompts(prompts) if prompts else [{"text": "A rigid object."}]
    if len(prompt_list) != 1 or set(prompt_list[0]) != {"text"}:
        raise ApiError(422, "all_objects takes no prompt or exactly one text prompt")
    return prompt_list


def _depth_and_intrinsics(
    state: ServerState, depth: UploadFile | None, intrinsics: str | None
) -> tuple[np.ndarray | None, Any]:
    depth_bytes = state.read_upload(depth, "depth")
    if depth_bytes is None:
        if intrinsics is not None:
            raise ApiError(422, "intrinsics given without a depth image")
        return None, None
    if intrinsics is None:
        raise ApiError(422, "depth given without intrinsics: poses need both")
    depth_array = decode_image(depth_bytes, what="depth")
    k = parse_json_field(intrinsics, "intrinsics")
    from graspsam.inference import CameraIntrinsics

    return depth_array, model_errors(lambda: CameraIntrinsics.from_any(k))


def _unknown_image_id(key: str) -> ApiError:
    return ApiError(404, f"unknown image_id {key!r} (expired from the cache?); upload the image again")


def _image_for_text(slot: ModelSlot, key: str, array: np.ndarray | None) -> np.ndarray:
    """The pixels text prompts are grounded on: the upload, or the cached image of ``key``."""
    if array is not None:
        return array
    with slot.lock:
        cached = slot.cached(key)
    if cached is None:
        raise _unknown_image_id(key)
    return cached.image


@router.post(
    "/api/predict",
    summary="grasps for prompts on an image (upload or image_id)",
    responses=errors(400, 404, 413, 422, 503),
)
def predict(
    state: State,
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

    slot = state.slot_for(model)
    prompt_list = _prompt_list(prompts, all_objects)
    data = state.read_upload(image, "image")
    if data is None and not image_id:
        raise ApiError(422, "no image: upload 'image' or pass an 'image_id' from /api/images")
    array = explain_image(decode_image(data)) if data is not None else None
    key = image_key(data) if data is not None else str(image_id)
    depth_array, k = _depth_and_intrinsics(state, depth, intrinsics)
    if rerank and depth_array is None:
        raise ApiError(422, "rerank needs a depth image and the intrinsics (the outcome model reads "
                            "metric depth)")
    reranker = state.reranker() if rerank else None
    if any("text" in p for p in prompt_list):
        # Grounded here, outside the model's lock: the text model's load (seconds, or a failure)
        # and its run never hold up other requests' point and box prompts.
        prompt_list = state.ground(_image_for_text(slot, key, array), prompt_list, all_objects)

    def job(s: ModelSlot) -> dict[str, Any]:
        t0 = time.perf_counter()
        if array is None:
            cached = s.cached(key)
            if cached is None:
                raise _unknown_image_id(key)
            s.predictor().set_image_state(cached)
            encode_ms = 0.0
        else:
            _, encode_ms = s.encode(key, array)
        pred = s.predictor()
        prediction = predict_grasps(
            pred, prompt_list, top_k=top_k, reranker=reranker, depth=depth_array, intrinsics=k,
            depth_scale=depth_scale, include_mask=include_mask,
        )
        h, w = pred.image_state.original_size
        return {
            "image_id": key,
            "model": s.name,
            "reranked_by": None if reranker is None else reranker.name,
            "image_size": [h, w],
            "results": prediction.items,
            "timings_ms": {"encode": encode_ms, "total": (time.perf_counter() - t0) * 1e3},
        }

    return run_model(slot, job)
