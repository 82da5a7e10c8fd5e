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

The package: app (create_app, error answers, body limit), routes (the endpoints, module level on an
APIRouter; state in request.app.state.graspsam), state (ServerState: models, limits, the text and
rerank models), slots (one model's predictor, lock and cache), decoding (uploads and JSON fields),
schema (the OpenAPI additions).
"""

from graspsam.apps.server.app import create_app
from graspsam.apps.server.decoding import (
    MAX_INT_DIGITS,
    MAX_JSON_CHARS,
    MAX_JSON_DEPTH,
    ApiError,
    decode_image,
    parse_json_field,
    parse_prompts,
)
from graspsam.apps.server.schema import ERROR_STATUSES, INTRINSICS_SCHEMA, PROMPTS_SCHEMA, UPLOAD_MEDIA_TYPES
from graspsam.apps.server.slots import ModelSlot
from graspsam.apps.server.state import DEFAULT_CACHE_BYTES, DEFAULT_MAX_UPLOAD, ServerState

__all__ = [
    "DEFAULT_CACHE_BYTES",
    "DEFAULT_MAX_UPLOAD",
    "ERROR_STATUSES",
    "INTRINSICS_SCHEMA",
    "MAX_INT_DIGITS",
    "MAX_JSON_CHARS",
    "MAX_JSON_DEPTH",
    "PROMPTS_SCHEMA",
    "UPLOAD_MEDIA_TYPES",
    "ApiError",
    "ModelSlot",
    "ServerState",
    "create_app",
    "decode_image",
    "parse_json_field",
    "parse_prompts",
]
