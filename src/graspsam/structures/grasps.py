"""Planar parallel-jaw grasps as rotated rectangles, vectorised.

Conventions (one for the whole package):

* Pixel coordinates are **(x, y)**: x = column to the right, y = row downwards.
* ``angle`` is in **radians, counter-clockwise as seen on the screen** (i.e. with the y axis pointing
  up), wrapped to ``[-pi/2, pi/2)``. A parallel-jaw grasp is symmetric under a rotation by pi, so
  angles are compared modulo pi. The grasp axis (the direction the jaws close along) points along
  ``(cos(angle), -sin(angle))`` in (x, y) pixels. This is the GG-CNN / Cornell convention
  (``atan2(-d_row, d_col)``); Jacquard's file angle is in y-down degrees, hence negated on load.
* ``width`` is the **opening**: the rectangle's length along the grasp axis, in pixels.
* ``jaw`` is the jaw size: the rectangle's extent across the grasp axis, in pixels.
* ``quality`` is a score in [0, 1] (1 for ground truth).
* ``corners`` are ``(N, 4, 2)`` (x, y): p0 -> p1 runs along the grasp axis, p1 -> p2 across it,
  as in Cornell's files.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles (radians) to ``[-pi/2, pi/2)``: the grasp symmetry is pi."""
    return (np.asarray(angle, dtype=np.float64) + np.pi / 2) % np.pi - np.pi / 2


@dataclass
class Grasps:
    """N grasps. Arrays: ``center`` (N, 2) xy; ``angle``, ``width``, ``jaw``, ``quality`` (N,)."""

    center: np.ndarray
    angle: np.ndarray
    width: np.ndarray
    jaw: np.ndarray
    quality: np.ndarray

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, dtype=np.float64).reshape(-1, 2)
        n = len(self.center)
        self.angle = wrap_angle(np.broadcast_to(np.asarray(self.angle, dtype=np.float64), (n,))).copy()
        for name in ("width", "jaw", "quality"):
            value = np.broadcast_to(np.asarray(getattr(self, name), dtype=np.float64), (n,)).copy()
            setattr(self, name, value)
        if (self.width < 0).any() or (self.jaw < 0).any():
            raise ValueError("grasp width and jaw must be non-negative")

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def empty(cls) -> Grasps:
        z = np.zeros(0)
        return cls(np.zeros((0, 2)), z, z, z, z)

    @classmethod
    def concatenate(cls, items: list[Grasps]) -> Grasps:
        if not items:
            return cls.empty()
        return cls(
            np.concatenate([g.center for g in items]),
            np.concatenate([g.angle for g in items]),
            np.concatenate([g.width for g in items]),
            np.concatenate([g.jaw for g in items]),
            np.concatenate([g.quality for g in items]),
        )

    @classmethod
    def from_corners(cls, corners: np.ndarray, quality: np.ndarray | float = 1.0) -> Grasps:
        """From ``(N, 4, 2)`` (x, y) corners with p0->p1 along the grasp axis (Cornell order)."""
        c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
        center = c.mean(axis=1)
        axis = c[:, 1] - c[:, 0]
        across = c[:, 2] - c[:, 1]
        angle = np.arctan2(-axis[:, 1], axis[:, 0])
        return cls(center, angle, np.linalg.norm(axis, axis=1), np.linalg.norm(across, axis=1), quality)

    # --- views --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.center)

    def __getitem__(self, index: Any) -> Grasps:
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        return Grasps(
            self.center[index], self.angle[index], self.width[index], self.jaw[index], self.quality[index]
        )

    @property
    def axis(self) -> np.ndarray:
        """Unit vectors (N, 2) in (x, y) pixels along the closing direction."""
        return np.stack([np.cos(self.angle), -np.sin(self.angle)], axis=1)

    @property
    def corners(self) -> np.ndarray:
        """(N, 4, 2) corners in (x, y): p0 -> p1 along the grasp axis, p1 -> p2 across it."""
        a = self.axis * (self.width / 2)[:, None]
        normal = np.stack([-self.axis[:, 1], self.axis[:, 0]], axis=1) * (self.jaw / 2)[:, None]
        c = self.center
        return np.stack([c - a - normal, c + a - normal, c + a + normal, c - a + normal], axis=1)

    def sorted(self, descending: bool = True) -> Grasps:
        """Sorted by quality (stable, so equal qualities keep their order)."""
        order = np.argsort(-self.quality if descending else self.quality, kind="stable")
        return self[order]

    def scaled(self, sx: float, sy: float | None = None) -> Grasps:
        """Scale the geometry, e.g. from a model's input resolution back to the original image.

        A non-uniform scale turns a rotated rectangle into a parallelogram; the result is the rectangle
        whose axis is the scaled p0->p1 edge and whose sides are the scaled edge lengths.
        """
        sy = sx if sy is None else sy
        if np.isclose(sx, sy):
            return Grasps(self.center * sx, self.angle, self.width * sx, self.jaw * sx, self.quality)
        corners = self.corners * np.array([sx, sy])
        return Grasps.from_corners(corners, self.quality)

    def translated(self, dx: float, dy: float) -> Grasps:
        return Grasps(self.center + np.array([dx, dy]), self.angle, self.width, self.jaw, self.quality)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready list of grasps (pixels, radians and degrees)."""
        return {
            "grasps": [
                {
                    "center": [float(x), float(y)],
                    "angle": float(a),
                    "angle_deg": float(np.degrees(a)),
                    "width": float(w),
                    "jaw": float(j),
                    "quality": float(q),
                    "corners": c.tolist(),
                }
                for (x, y), a, w, j, q, c in zip(
                    self.center, self.angle, self.width, self.jaw, self.quality, self.corners
                )
            ]
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Grasps:
        items = data["grasps"]
        if not items:
            return cls.empty()
        return cls(
            np.array([g["center"] for g in items]),
            np.array([g["angle"] for g in items]),
            np.array([g["width"] for g in items]),
            np.array([g["jaw"] for g in items]),
            np.array([g["quality"] for g in items]),
        )
