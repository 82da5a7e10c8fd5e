"""What every endpoint reads from ``app.state.graspsam``: the models, the upload limit, and the text
and rerank models, each loaded on first use; and the mapping of model errors to HTTP statuses.

Model calls are serialised with a lock per model (a predictor is not thread-safe); text prompts are
grounded to boxes outside that lock, so loading or running the text model never holds up point or
box prompts of other requests, and a text model that failed to load is remembered (later text
prompts fail at once with the same message).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from graspsam.apps.server.decoding import ApiError
from graspsam.apps.server.slots import ModelSlot
from graspsam.inference import language
from graspsam.inference.language import (
    LanguageModelUnavailable,
    NoObjectDetected,
    PickleWeightsRefused,
    normalize_caption,
)
from graspsam.structures.prompts import PromptError

DEFAULT_MAX_UPLOAD = 20 * 1024 * 1024
DEFAULT_CACHE_BYTES = 512 * 1024 * 1024


class ServerState:
    """The models a server runs (one ModelSlot each), its limits, and its lazily loaded helpers."""

    def __init__(
        self,
        models: dict[str, Any] | list[str] | str,
        *,
        default_model: str | None = None,
        max_upload_bytes: int = DEFAULT_MAX_UPLOAD,
        cache_bytes: int = DEFAULT_CACHE_BYTES,
        cache_items: int | None = None,
        text_detector: Any = None,
        text_detector_factory: Callable[[], Any] | None = None,
        outcome_model: Any = "grasp_outcome_default",
    ) -> None:
        if isinstance(models, str):
            models = [models]
        if isinstance(models, list):
            models = {str(Path(m).name) if Path(m).exists() else str(m): m for m in models}
        if not models:
            raise ValueError("create_app needs at least one model")
        if cache_bytes < 0:
            raise ValueError(f"cache_bytes must be >= 0, got {cache_bytes}")
        if cache_items is not None and cache_items < 1:
            raise ValueError(f"cache_items must be >= 1, got {cache_items}")
        default = default_model or next(iter(models))
        if default not in models:
            raise ValueError(f"default_model {default!r} is not among {sorted(models)}")
        if text_detector_factory is None and text_detector is None:
            # Looked up when the app is made, so a replaced GroundingDINO (tests, plugins) is used.
            text_detector_factory = language.GroundingDINO
        self.default = default
        self.max_upload_bytes = max_upload_bytes
        self.slots = {name: ModelSlot(name, spec, cache_bytes, cache_items) for name, spec in models.items()}
        self.outcome_model = outcome_model
        self._text_detector = text_detector
        self._text_detector_factory = text_detector_factory
        self._text_detector_error: tuple[int, str] | None = None
        self._reranker: Any = None
        self._detector_lock = threading.Lock()  # loading the text model
        self.detector_run_lock = threading.Lock()  # running it (one model object, not thread-safe)
        self._reranker_lock = threading.Lock()

    def slot_for(self, name: str | None) -> ModelSlot:
        key = name or self.default
        if key not in self.slots:
            raise ApiError(404, f"unknown model {key!r}; available: {sorted(self.slots)}")
        return self.slots[key]

    def read_upload(self, upload: Any, what: str) -> bytes | None:
        """The bytes of an UploadFile (None when the field was not sent), refused over the limit."""
        if upload is None:
            return None
        data = upload.file.read(self.max_upload_bytes + 1)
        if len(data) > self.max_upload_bytes:
            raise ApiError(413, f"{what} upload is larger than {self.max_upload_bytes} bytes")
        return data

    def reranker(self) -> Any:
        from graspsam.inference import GraspReranker

        with self._reranker_lock:
            if self._reranker is None:
                try:
                    self._reranker = GraspReranker(self.outcome_model)
                except (ValueError, OSError) as exc:  # a server set up with a missing or bad file
                    raise ApiError(503, f"the grasp-outcome model for rerank could not be loaded: "
                                        f"{exc}") from None
            return self._reranker

    def text_detector(self) -> Any:
        # Never called with a model lock held: a slow or failing load must not stall point prompts.

        with self._detector_lock:
            if self._text_detector is None:
                if self._text_detector_error is not None:
                    raise ApiError(*self._text_detector_error)
                try:
                    self._text_detector = self._text_detector_factory()
                except (LanguageModelUnavailable, OSError, ValueError) as exc:
                    # A pickle-only folder is refused as such (422: this server will never take text
                    # prompts); a model that could not be fetched is 503. Either way, remembered.
                    status = 422 if isinstance(exc, PickleWeightsRefused) else 503
                    message = f"text prompts are unavailable on this server: {exc}"
                    self._text_detector_error = (status, message)
                    raise ApiError(*self._text_detector_error) from None
            return self._text_detector

    def ground(self, image: np.ndarray, prompts: list[dict[str, Any]], all_objects: bool
               ) -> list[dict[str, Any]]:
        """``prompts`` with each text prompt replaced by the boxes the text model finds in ``image``."""
        detector = self.text_detector()

        def run() -> list[dict[str, Any]]:
            with self.detector_run_lock:
                return _ground_prompts(detector, image, prompts, all_objects)

        return model_errors(run)


def model_errors(fn: Callable[[], Any]) -> Any:
    """``fn()``, with what the model layer raises answered as HTTP statuses."""
    from graspsam.inference.loading import ModelNotFoundError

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


def run_model(slot: ModelSlot, fn: Callable[[ModelSlot], Any]) -> Any:
    """``fn(slot)`` with the slot's lock held, its errors as in :func:`model_errors`."""

    def locked() -> Any:
        with slot.lock:
            return fn(slot)

    return model_errors(locked)


def _ground_prompts(
    detector: Any, image: np.ndarray, prompts: list[dict[str, Any]], all_objects: bool
) -> list[dict[str, Any]]:
    """Text prompts replaced by the boxes the text model finds (the best one, or every one with
    ``all_objects``), in the predictor's own form: a box prompt whose ``meta`` names the detection."""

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
