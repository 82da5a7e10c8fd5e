"""create_app: the FastAPI application of graspsam.apps.server, its error answers and body limit."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from graspsam.apps.server.decoding import ApiError
from graspsam.apps.server.state import DEFAULT_CACHE_BYTES, DEFAULT_MAX_UPLOAD, ServerState

DESCRIPTION = (
    "Prompt-driven grasp detection (GraspSAM). Coordinates are original image pixels (x = column, "
    "y = row); angles radians CCW on screen; widths pixels. Every error answer is "
    '{"detail": "<message>"}.'
)


def create_app(
    models: dict[str, Any] | list[str] | str = "graspsam_default",
    *,
    default_model: str | None = None,
    max_upload_bytes: int = DEFAULT_MAX_UPLOAD,
    cache_bytes: int = DEFAULT_CACHE_BYTES,
    cache_items: int | None = None,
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
        cache_items: also keep at most this many encoded images per model (default: no count bound).
        text_detector / text_detector_factory: the text grounder for ``text`` prompts (the factory is
            called once, on the first text prompt); without either, text prompts load Grounding DINO's
            default weights, which fails with a clear 503 when they are not available offline. A
            failed load is remembered: later text prompts get the same 503 without a new attempt.
        outcome_model: the grasp-outcome model of ``rerank=true`` requests (a bundled name, a file or a
            ``GraspOutcomeNet``), loaded on the first such request.
    """
    from fastapi import FastAPI
    from fastapi.exceptions import RequestValidationError

    from graspsam.apps.server.routes import router, server_version
    from graspsam.apps.server.schema import build_openapi

    state = ServerState(
        models, default_model=default_model, max_upload_bytes=max_upload_bytes, cache_bytes=cache_bytes,
        cache_items=cache_items, text_detector=text_detector, text_detector_factory=text_detector_factory,
        outcome_model=outcome_model,
    )
    app = FastAPI(title="graspsam", version=server_version(), description=DESCRIPTION)
    app.state.graspsam = state
    app.add_middleware(BodyLimit, max_bytes=max_upload_bytes)
    app.add_exception_handler(ApiError, api_error_answer)
    app.add_exception_handler(RequestValidationError, validation_error_answer)
    app.include_router(router)
    app.openapi = lambda: build_openapi(app)  # type: ignore[method-assign]
    return app


async def api_error_answer(_request: Any, exc: ApiError) -> Any:
    from fastapi.responses import JSONResponse

    return JSONResponse(status_code=exc.status, content={"detail": exc.message})


async def validation_error_answer(_request: Any, exc: Any) -> Any:
    """FastAPI's own checks (types, ranges) answered in the one error model, as a sentence."""
    from fastapi.responses import JSONResponse

    parts = []
    for err in exc.errors():
        where = ".".join(str(x) for x in err.get("loc", ()) if x not in ("body", "query"))
        parts.append(f"{where}: {err.get('msg', 'invalid')}" if where else str(err.get("msg", "invalid")))
    return JSONResponse(status_code=422, content={"detail": "; ".join(parts) or "invalid request"})


class BodyLimit:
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

        async def limited_receive() -> dict:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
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
