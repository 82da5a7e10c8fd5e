"""Prompts, in the vocabulary of segment-anything's predictor.

Conventions (identical to ``SamPredictor.predict``):

* ``point_coords``: ``(N, 2)`` float array of **(x, y)** pixel coordinates in the image the prompt
  refers to: x = column index, y = row index, so integer values are pixel centres (as in SAM, whose
  prompt encoder adds 0.5 before encoding, and in OpenCV's camera matrices).
* ``point_labels``: ``(N,)`` int array, **1 = foreground, 0 = background**.
* ``box``: length-4 float array **XYXY** (x_min, y_min, x_max, y_max) in the same pixels.
* ``text``: a phrase, resolved to boxes by a language grounding model.

A prompt may combine points and a box. ``text`` cannot be combined with geometric prompts.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np

# How a prompt is made from an object's mask, in evaluation, training and simulation: k random
# foreground clicks, the mask's tight box, the box plus clicks, or the object's name.
PromptKind = Literal["1point", "3points", "5points", "10points", "box", "mixed", "text"]
PROMPT_KINDS: tuple[str, ...] = get_args(PromptKind)

# Spellings earlier releases took; accepted with a DeprecationWarning until the next minor release.
_DEPRECATED_KINDS = {
    "point1": "1point", "points1": "1point",
    "3point": "3points", "points3": "3points",
    "5point": "5points", "points5": "5points",
    "10point": "10points", "points10": "10points",
}


class PromptError(ValueError):
    """A prompt that cannot be used: wrong shape, outside the image, empty."""


def prompt_kind(name: str) -> PromptKind:
    """``name`` as a :data:`PromptKind`; an old spelling (``points10``, ``10point``) is accepted with a
    ``DeprecationWarning``, anything else is a ``ValueError`` listing the kinds."""
    if name in PROMPT_KINDS:
        return name  # type: ignore[return-value]
    if name in _DEPRECATED_KINDS:
        new = _DEPRECATED_KINDS[name]
        warnings.warn(f"prompt kind {name!r} is deprecated; use {new!r}", DeprecationWarning, stacklevel=2)
        return new  # type: ignore[return-value]
    raise ValueError(f"unknown prompt kind {name!r}; choose from {', '.join(PROMPT_KINDS)}")


def clicks_of(kind: PromptKind) -> int:
    """How many foreground clicks a prompt of ``kind`` has (0 for ``box`` and ``text``; ``mixed`` is
    a box plus a caller-chosen number of clicks, so it has no fixed count)."""
    if kind in ("box", "text"):
        return 0
    if kind == "mixed":
        raise ValueError("a 'mixed' prompt's number of clicks is set by the caller")
    return int(kind.removesuffix("s").removesuffix("point"))


def _numbers(value: Any, dtype: type, name: str) -> np.ndarray:
    """``value`` as an array of ``dtype``; a value that is not numbers, or too large for the dtype (a
    400-digit integer), is a :class:`PromptError` naming ``name``."""
    try:
        return np.asarray(value, dtype=dtype)
    except (OverflowError, TypeError, ValueError) as exc:
        raise PromptError(f"{name} must be numbers within range: {exc}") from None


@dataclass
class Prompt:
    point_coords: np.ndarray | None = None
    point_labels: np.ndarray | None = None
    box: np.ndarray | None = None
    text: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.point_coords is not None:
            pts = _numbers(self.point_coords, np.float32, "point_coords")
            if pts.ndim == 1 and pts.shape[0] == 2:
                pts = pts[None]
            if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
                raise PromptError(f"point_coords must have shape (N, 2) with N >= 1, got {pts.shape}")
            if not np.isfinite(pts).all():
                raise PromptError("point_coords contains NaN or infinite values")
            labels = (
                np.ones(len(pts), dtype=np.int64)
                if self.point_labels is None
                else _numbers(self.point_labels, np.int64, "point_labels").reshape(-1)
            )
            if labels.shape[0] != pts.shape[0]:
                raise PromptError(f"{pts.shape[0]} points but {labels.shape[0]} point_labels")
            if not np.isin(labels, (0, 1)).all():
                raise PromptError(f"point_labels must be 1 (foreground) or 0 (background), got {labels}")
            self.point_coords, self.point_labels = pts, labels
        elif self.point_labels is not None:
            raise PromptError("point_labels given without point_coords")
        if self.box is not None:
            box = _numbers(self.box, np.float32, "box").reshape(-1)
            if box.shape[0] != 4 or not np.isfinite(box).all():
                raise PromptError(f"box must be 4 finite numbers XYXY, got {self.box!r}")
            if box[2] < box[0] or box[3] < box[1]:
                raise PromptError(f"box must be XYXY with x_max >= x_min and y_max >= y_min, got {box}")
            self.box = box
        if self.text is not None:
            if not isinstance(self.text, str) or not self.text.strip():
                raise PromptError("text prompt must be a non-empty string")
            if self.point_coords is not None or self.box is not None:
                raise PromptError("a text prompt cannot be combined with points or a box")
        if self.is_empty:
            raise PromptError("no prompt: give point_coords, a box or text")

    @property
    def is_empty(self) -> bool:
        return self.point_coords is None and self.box is None and self.text is None

    @property
    def kind(self) -> str:
        """'text', 'box', 'points', or 'mixed' (points and box)."""
        if self.text is not None:
            return "text"
        if self.box is not None and self.point_coords is not None:
            return "mixed"
        return "box" if self.box is not None else "points"

    def check_inside(self, height: int, width: int) -> None:
        """Raise :class:`PromptError` naming the first coordinate outside a ``height x width`` image."""
        if self.point_coords is not None:
            for i, (x, y) in enumerate(self.point_coords):
                if not (0 <= x <= width and 0 <= y <= height):
                    raise PromptError(
                        f"point {i} at (x={x:g}, y={y:g}) is outside the {width}x{height} image"
                    )
        if self.box is not None:
            x0, y0, x1, y1 = self.box
            if x0 < 0 or y0 < 0 or x1 > width or y1 > height:
                raise PromptError(f"box {self.box.tolist()} is outside the {width}x{height} image")

    def scaled(self, sx: float, sy: float) -> Prompt:
        """The same prompt with x multiplied by ``sx`` and y by ``sy``."""
        scale = np.array([sx, sy], dtype=np.float32)
        return Prompt(
            point_coords=None if self.point_coords is None else self.point_coords * scale,
            point_labels=None if self.point_labels is None else self.point_labels.copy(),
            box=None if self.box is None else self.box * np.tile(scale, 2),
            text=self.text,
            meta=dict(self.meta),
        )

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind}
        if self.point_coords is not None:
            out["point_coords"] = self.point_coords.tolist()
            out["point_labels"] = self.point_labels.tolist()
        if self.box is not None:
            out["box"] = self.box.tolist()
        if self.text is not None:
            out["text"] = self.text
        return out


def as_prompt(value: Prompt | dict[str, Any]) -> Prompt:
    """``value`` (a :class:`Prompt` or a dict of its fields) as a :class:`Prompt`; a clear error otherwise."""
    if isinstance(value, Prompt):
        return value
    if not isinstance(value, dict):
        raise PromptError(f"a prompt must be a Prompt or a dict, got {type(value).__name__}")
    unknown = set(value) - {"point_coords", "point_labels", "box", "text", "meta"}
    if unknown:
        raise PromptError(f"unknown prompt keys {sorted(unknown)}; use point_coords, point_labels, box, text")
    try:
        return Prompt(**value)
    except PromptError:
        raise
    except (TypeError, ValueError) as exc:
        raise PromptError(f"invalid prompt {value!r}: {exc}") from exc
