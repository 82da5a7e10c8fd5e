"""Text prompts: Grounding DINO turns a phrase into boxes, which become GraspSAM box prompts.

This is how the paper handles language (and how LangSAM does): text -> open-vocabulary detector ->
boxes -> the promptable model. The category-agnostic mode uses one fixed phrase, ``"A rigid object."``,
and grasps every detected box; when the detector finds nothing that is a failure
(:class:`NoObjectDetected`), never an empty success.

Grounding DINO runs through HuggingFace ``transformers`` (the ``[language]`` extra):
``GroundingDinoForObjectDetection`` + ``GroundingDinoProcessor``. Weights come from a local folder
(``save_pretrained`` layout) or a hub id such as ``IDEA-Research/grounding-dino-tiny``; a local folder
never touches the network, and with ``HF_HUB_OFFLINE=1`` or ``GRASPSAM_OFFLINE=1`` (or
``local_files_only=True``) a hub id is only looked up in the local HF cache. When neither works the
error says so and how to fix it; a hub id that could not be fetched is remembered for the process
and the HuggingFace libraries are switched offline, so a second attempt fails at once instead of
retrying the network. Only safetensors weights are loaded: a folder whose weights are a pickle
(``pytorch_model.bin``) is refused, since unpickling can run code.
"""

from __future__ import annotations

import inspect
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from graspsam.structures.prompts import PromptError

DEFAULT_GROUNDING_MODEL = "IDEA-Research/grounding-dino-tiny"
CATEGORY_AGNOSTIC_PROMPT = "A rigid object."


class NoObjectDetected(PromptError):
    """The text grounding model found no box for a text prompt."""


class LanguageModelUnavailable(RuntimeError):
    """Grounding DINO weights could not be found or loaded (offline, missing extra, bad folder)."""


class PickleWeightsRefused(LanguageModelUnavailable):
    """A Grounding DINO folder whose weights are a pickle (``pytorch_model.bin``), not safetensors."""


# Hub ids that could not be fetched in this process -> the error given; never retried.
_UNREACHABLE: dict[str, str] = {}


@dataclass
class TextDetections:
    """Boxes found for a phrase, XYXY in original image pixels, best score first."""

    boxes: np.ndarray  # (N, 4) float32
    scores: np.ndarray  # (N,) float32
    labels: list[str]
    text: str

    def __len__(self) -> int:
        return len(self.boxes)


class TextToBoxes(Protocol):
    """Anything that grounds a phrase into boxes; GraspPredictor accepts any of these."""

    def __call__(self, image: np.ndarray, text: str) -> TextDetections: ...


def normalize_caption(text: str) -> str:
    """Grounding DINO expects lower-case phrases each ending with '.' (``"a red mug."``)."""
    if not isinstance(text, str) or not text.strip():
        raise PromptError("text prompt must be a non-empty string")
    caption = " ".join(text.strip().lower().split())
    return caption if caption.endswith(".") else caption + "."


def _offline() -> bool:
    return any(
        os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")
        for name in ("HF_HUB_OFFLINE", "GRASPSAM_OFFLINE")
    )


def go_offline() -> None:
    """Switch huggingface_hub and transformers to offline mode for the rest of the process.

    After the hub was found unreachable once, every further lookup would wait for the same timeouts
    and retries again (about half a minute each). The switch is read from the environment at import
    and kept in ``huggingface_hub.constants``, so both are set.
    """
    os.environ["HF_HUB_OFFLINE"] = "1"
    try:
        import huggingface_hub.constants as hub_constants
    except ImportError:
        return
    hub_constants.HF_HUB_OFFLINE = True


class GroundingDINO:
    """Grounding DINO text -> boxes through HF transformers.

    Args:
        model: a local folder or a hub id (default ``IDEA-Research/grounding-dino-tiny``); or pass a
            ready ``model`` and ``processor`` object instead (e.g. a tiny one built from a config).
        box_threshold: keep boxes whose best token score is above this.
        text_threshold: token score above which a token counts towards the box's label.
        max_boxes: keep at most this many boxes (highest score first).
        nms_iou: boxes overlapping a better one by more than this IoU are dropped (None = keep all).
        device: torch device for the detector.
        local_files_only: never touch the network; default: True for local folders or HF_HUB_OFFLINE=1.
    """

    def __init__(
        self,
        model: str | Path | Any = DEFAULT_GROUNDING_MODEL,
        processor: Any | None = None,
        *,
        box_threshold: float = 0.35,
        text_threshold: float = 0.25,
        max_boxes: int = 20,
        nms_iou: float | None = 0.7,
        device: str = "cpu",
        local_files_only: bool | None = None,
    ) -> None:
        if not 0 <= box_threshold <= 1 or not 0 <= text_threshold <= 1:
            raise ValueError("box_threshold and text_threshold must be in [0, 1]")
        if max_boxes < 1:
            raise ValueError(f"max_boxes must be >= 1, got {max_boxes}")
        self.box_threshold = box_threshold
        self.text_threshold = text_threshold
        self.max_boxes = max_boxes
        self.nms_iou = nms_iou
        self.device = device
        if isinstance(model, (str, Path)):
            self.source = str(model)
            self.model, self.processor = _load(str(model), local_files_only)
        else:
            if processor is None:
                raise ValueError("pass a processor together with a model object")
            self.source = type(model).__name__
            self.model, self.processor = model, processor
        self.model.to(device).eval()

    def __call__(self, image: np.ndarray, text: str) -> TextDetections:
        import torch

        caption = normalize_caption(text)
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"image must be HWC uint8 RGB, got shape {img.shape} dtype {img.dtype}")
        h, w = img.shape[:2]
        inputs = self.processor(images=img, text=caption, return_tensors="pt")
        inputs = {k: v.to(self.device) if hasattr(v, "to") else v for k, v in inputs.items()}
        with torch.inference_mode():
            outputs = self.model(**inputs)
        post = self.processor.post_process_grounded_object_detection
        # transformers >= 4.55 renamed ``box_threshold`` to ``threshold``.
        key = "threshold" if "threshold" in inspect.signature(post).parameters else "box_threshold"
        found = post(
            outputs,
            inputs["input_ids"],
            **{key: self.box_threshold},
            text_threshold=self.text_threshold,
            target_sizes=[(h, w)],
        )[0]
        boxes = found["boxes"].float().cpu().numpy().reshape(-1, 4)
        scores = found["scores"].float().cpu().numpy().reshape(-1)
        # "text_labels" (>= 4.51) are the phrases; reading "labels" there would warn, so only as a fallback.
        raw = found["text_labels"] if "text_labels" in found else found.get("labels", [])
        labels = [str(s) for s in raw]
        labels = labels if len(labels) == len(boxes) else [caption] * len(boxes)
        # Clip to the image: a box prompt outside the image is rejected downstream.
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
        keep = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        order = [i for i in np.argsort(-scores, kind="stable") if keep[i]]
        if self.nms_iou is not None:
            order = _nms(boxes, order, self.nms_iou)
        order = order[: self.max_boxes]
        return TextDetections(
            boxes=boxes[order].astype(np.float32),
            scores=scores[order].astype(np.float32),
            labels=[labels[i] for i in order],
            text=caption,
        )


def _nms(boxes: np.ndarray, order: list[int], iou_max: float) -> list[int]:
    kept: list[int] = []
    for i in order:
        ok = True
        for j in kept:
            x0, y0 = np.maximum(boxes[i, :2], boxes[j, :2])
            x1, y1 = np.minimum(boxes[i, 2:], boxes[j, 2:])
            inter = max(x1 - x0, 0) * max(y1 - y0, 0)
            area = lambda b: (b[2] - b[0]) * (b[3] - b[1])  # noqa: E731
            union = area(boxes[i]) + area(boxes[j]) - inter
            if union > 0 and inter / union > iou_max:
                ok = False
                break
        if ok:
            kept.append(i)
    return kept


HUB_PROBE_SECONDS = 2.0


def hub_address() -> tuple[str, int]:
    """(host, port) of the HuggingFace hub this process would download from (``HF_ENDPOINT``)."""
    from urllib.parse import urlparse

    url = urlparse(os.environ.get("HF_ENDPOINT") or "https://huggingface.co")
    return url.hostname or "huggingface.co", url.port or (80 if url.scheme == "http" else 443)


def hub_reachable(timeout: float = HUB_PROBE_SECONDS) -> bool:
    """Whether a TCP connection to the hub opens within ``timeout`` seconds."""
    import socket

    try:
        with socket.create_connection(hub_address(), timeout=timeout):
            return True
    except OSError:
        return False


def _load(source: str, local_files_only: bool | None) -> tuple[Any, Any]:
    try:
        from transformers import GroundingDinoForObjectDetection, GroundingDinoProcessor
    except ImportError as exc:
        raise LanguageModelUnavailable(
            "text prompts need HuggingFace transformers: pip install 'graspsam[language]'"
        ) from exc
    is_local = Path(source).expanduser().is_dir()
    if not is_local and (Path(source).suffix or source.startswith((".", "/", "~"))):
        raise LanguageModelUnavailable(f"Grounding DINO folder {source!r} does not exist")
    path = str(Path(source).expanduser()) if is_local else source
    if is_local:
        folder = Path(path)
        pickles = sorted(p.name for p in folder.glob("*.bin")) + sorted(p.name for p in folder.glob("*.pt*"))
        if pickles and not any(folder.glob("*.safetensors")):
            raise PickleWeightsRefused(
                f"the Grounding DINO folder {path} holds its weights as {', '.join(pickles)} (a pickle, "
                "which can run code when loaded); only safetensors weights (model.safetensors) are "
                f"loaded. Use a copy saved as safetensors, such as the hub's {DEFAULT_GROUNDING_MODEL}."
            )
    elif source in _UNREACHABLE:
        raise LanguageModelUnavailable(_UNREACHABLE[source])
    if _offline():
        go_offline()
    offline = bool(local_files_only) if local_files_only is not None else (is_local or _offline())

    def load(local_only: bool) -> tuple[Any, Any]:
        model = GroundingDinoForObjectDetection.from_pretrained(
            path, local_files_only=local_only, use_safetensors=True
        )
        return model, GroundingDinoProcessor.from_pretrained(path, local_files_only=local_only)

    try:
        if offline:
            return load(True)
        try:  # a copy in the local HF cache needs no network round trip
            return load(True)
        except (OSError, ValueError):
            if not hub_reachable():
                # huggingface_hub retries an unreachable hub for ~25-30 s; one short connection
                # attempt answers the same question in at most HUB_PROBE_SECONDS.
                host, port = hub_address()
                raise OSError(f"no connection to {host}:{port} within {HUB_PROBE_SECONDS:g} s") from None
            return load(False)
    except (OSError, ValueError) as exc:
        where = (
            f"the folder {path!r} is not a Grounding DINO save_pretrained folder (config.json, "
            "model.safetensors, tokenizer and preprocessor files)"
            if is_local
            else f"{source!r} is not in the local HuggingFace cache and the hub could not be reached"
            + (" (HF_HUB_OFFLINE or GRASPSAM_OFFLINE is set)" if _offline() else "")
        )
        message = (
            f"cannot load Grounding DINO: {where}. Download it once on a machine with internet "
            f"(huggingface-cli download {DEFAULT_GROUNDING_MODEL}) or pass a local folder "
            f"(--grounding-model DIR). Original error: {exc}"
        )
        if not is_local:
            _UNREACHABLE[source] = message
            go_offline()  # later lookups of any hub id go straight to the local cache
        raise LanguageModelUnavailable(message) from exc


def category_agnostic_boxes(
    image: np.ndarray, grounder: TextToBoxes, text: str = CATEGORY_AGNOSTIC_PROMPT
) -> TextDetections:
    """Every object box for the fixed category-agnostic phrase; :class:`NoObjectDetected` if none."""
    found = grounder(image, text)
    if len(found) == 0:
        raise NoObjectDetected(f"no object detected for the prompt {text!r}")
    return found
