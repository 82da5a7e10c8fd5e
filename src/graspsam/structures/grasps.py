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
* ``xywhr`` is the same rectangle as Ultralytics' oriented boxes write it (``cx, cy, w, h, r`` with r
  in image axes, so ``r = -angle`` modulo pi).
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

    # --- oriented boxes (Ultralytics OBB) ------------------------------------------------------
    # Ultralytics' ``xywhr`` turns its w side from +x towards +y in image axes (clockwise on screen),
    # the opposite sense of our angle, and keeps r in [0, pi).

    @classmethod
    def from_xywhr(cls, xywhr: np.ndarray, quality: np.ndarray | float = 1.0) -> Grasps:
        """From ``(N, 5)`` oriented boxes ``cx, cy, w, h, r`` (Ultralytics OBB ``xywhr``, r in radians
        in image axes), w read as the opening and h as the jaw."""
        r = _as_rows(xywhr, 5, "xywhr rows (cx, cy, w, h, r)")
        return cls(r[:, 0:2], -r[:, 4], r[:, 2], r[:, 3], quality)

    @property
    def xywhr(self) -> np.ndarray:
        """``(N, 5)`` ``cx, cy, w, h, r`` as Ultralytics' OBB ``xywhr``: w = opening, h = jaw, r =
        ``-angle`` modulo pi in [0, pi) (radians in image axes, y down), the same rectangles as
        :attr:`corners`."""
        r = np.mod(-self.angle, np.pi)
        return np.stack([self.center[:, 0], self.center[:, 1], self.width, self.jaw, r], axis=1)

    # --- dataset formats ------------------------------------------------------------------------
    # Jacquard and Grasp-Anything write the angle in degrees measured in image axes (y down), i.e.
    # clockwise on screen; our angle is counter-clockwise on screen, hence the sign flip on both ways.

    @classmethod
    def from_jacquard(cls, rows: np.ndarray, quality: np.ndarray | float = 1.0) -> Grasps:
        """From Jacquard ``(N, 5)`` rows ``x;y;theta_deg;opening;jaw`` (image pixels)."""
        r = _as_rows(rows, 5, "Jacquard rows (x, y, theta_deg, opening, jaw)")
        return cls(r[:, 0:2], -np.radians(r[:, 2]), r[:, 3], r[:, 4], quality)

    def to_jacquard(self) -> np.ndarray:
        """``(N, 5)`` rows ``x, y, theta_deg, opening, jaw`` as Jacquard writes them (theta y-down)."""
        return np.stack(
            [self.center[:, 0], self.center[:, 1], -np.degrees(self.angle), self.width, self.jaw], axis=1
        ).reshape(-1, 5)

    def to_jacquard_text(self) -> str:
        """The ``*_grasps.txt`` body: one ``x;y;theta;opening;jaw`` line each, CRLF like the dataset."""
        return "".join(
            ";".join(np.format_float_positional(v, precision=5, trim="-") for v in row) + "\r\n"
            for row in self.to_jacquard()
        )

    @classmethod
    def from_grasp_anything(cls, rows: Any, keep_quality: bool = False) -> Grasps:
        """From a Grasp-Anything ``(N, 6)`` tensor/array ``[q, x, y, w, h, theta_deg]``.

        The file's ``q`` is a tiny positive score (~0.01) for positive labels, not a probability, so
        ground truth gets quality 1 unless ``keep_quality``.
        """
        if hasattr(rows, "detach"):
            rows = rows.detach().cpu().numpy()
        r = _as_rows(rows, 6, "Grasp-Anything rows [q, x, y, w, h, theta_deg]")
        return cls(r[:, 1:3], -np.radians(r[:, 5]), r[:, 3], r[:, 4], r[:, 0] if keep_quality else 1.0)

    def to_grasp_anything(self) -> np.ndarray:
        """``(N, 6)`` float32 ``[q, x, y, w, h, theta_deg]`` (theta y-down, in [0, 180))."""
        theta = np.mod(-np.degrees(self.angle), 180.0)
        return (
            np.stack(
                [self.quality, self.center[:, 0], self.center[:, 1], self.width, self.jaw, theta], axis=1
            )
            .reshape(-1, 6)
            .astype(np.float32)
        )

    @classmethod
    def from_cornell(cls, corners: np.ndarray) -> Grasps:
        """From Cornell ``(N, 4, 2)`` (x, y) corners, p0->p1 along the grasp axis (as in ``cpos.txt``)."""
        return cls.from_corners(corners)

    def to_cornell(self) -> np.ndarray:
        """``(N, 4, 2)`` (x, y) corners in Cornell's vertex order."""
        return self.corners

    def to_cornell_text(self) -> str:
        """A ``pcd*cpos.txt`` body: four ``x y`` lines per rectangle, CRLF like the dataset."""
        return "".join(f"{x:.3f} {y:.3f}\r\n" for x, y in self.corners.reshape(-1, 2))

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

    # Pixel centres sit at integer coordinates here (pixel j is x = j), as the grasp maps sample them
    # (graspsam.structures.grasp_maps), so a transformed image and its transformed grasps draw maps
    # that are exactly the transformed maps.
    def rotated90(self, k: int, shape: tuple[int, int]) -> Grasps:
        """The grasps of ``np.rot90(image, k)``: ``k`` quarter turns counter-clockwise on screen of an
        image of ``shape`` (H, W). Each turn maps (x, y) to (y, W - 1 - x) and adds pi/2 to the angle."""
        h, w = int(shape[0]), int(shape[1])
        center, angle = self.center.copy(), self.angle.copy()
        for _ in range(int(k) % 4):
            center = np.stack([center[:, 1], (w - 1) - center[:, 0]], axis=1)
            angle = angle + np.pi / 2
            h, w = w, h
        return Grasps(center, angle, self.width, self.jaw, self.quality)

    def flipped_lr(self, image_width: int) -> Grasps:
        """The grasps of ``image[:, ::-1]`` (mirrored left-right): x -> W - 1 - x, angle -> -angle."""
        center = np.stack([(image_width - 1) - self.center[:, 0], self.center[:, 1]], axis=1)
        return Grasps(center, -self.angle, self.width, self.jaw, self.quality)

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


def _as_rows(rows: Any, ncol: int, what: str) -> np.ndarray:
    r = np.asarray(rows, dtype=np.float64)
    if r.size == 0:
        return np.zeros((0, ncol))
    if r.ndim == 1 and r.shape[0] == ncol:
        r = r[None]
    if r.ndim != 2 or r.shape[1] != ncol:
        raise ValueError(f"{what}: expected shape (N, {ncol}), got {r.shape}")
    if not np.isfinite(r).all():
        raise ValueError(f"{what}: contains NaN or infinite values")
    return r
