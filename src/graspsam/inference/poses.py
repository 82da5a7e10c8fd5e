"""Planar grasps (image pixels) -> 6-DoF gripper poses in the camera frame, for a robot.

Frames and conventions
----------------------
* **Camera frame = ROS optical frame** (REP 103 ``*_optical_frame``): origin at the optical centre,
  **x right, y down, z forward** (out of the lens). Units: metres.
* **Pixels**: (x, y) = (column, row) with integer values at pixel *centres*, the convention of the
  grasp maps (:mod:`graspsam.structures.grasp_maps`), of OpenCV and of ``CameraInfo.k``, so a grasp
  centre is used as ``(u, v)`` directly. Depth is read at pixel ``(round(v), round(u))``.
* **Deprojection** (pinhole): ``X = (u - cx) Z / fx``, ``Y = (v - cy) Z / fy``.
* **Gripper frame** (before the optional ``gripper_rotation``): **z = approach** (the direction the
  hand moves to grasp, default the optical axis +z, i.e. top-down for a camera looking at the table),
  **x = closing axis** (the direction the jaws move along), y = z x x. For a grasp of angle θ
  (CCW on screen, see :mod:`graspsam.structures.grasps`) the closing axis on screen is
  ``(cos θ, -sin θ)``, i.e. ``(cos θ, -sin θ, 0)`` in the optical frame, so the top-down rotation is
  ``Rz(-θ)``. Grasp angles are wrapped to ``[-pi/2, pi/2)``, which already picks the branch with the
  smaller wrist rotation (a parallel-jaw grasp is symmetric under pi).
* Robots disagree on which gripper axis is which; ``gripper_rotation`` (3x3, applied on the right:
  ``R = R_grasp @ gripper_rotation``) adapts the frame without touching this module.
* **Quaternions are (x, y, z, w)** (ROS ``geometry_msgs/Quaternion`` order), unit norm, w >= 0.
* **Depth** is read as ``depth_raw * depth_scale`` metres (RealSense / ROS ``16UC1``: scale 0.001);
  NaN, inf and values <= 0 are invalid. The grasp depth is a robust statistic: the median of valid
  depths inside the object mask within ``window`` pixels of the grasp centre, widening to the
  rectangle and then the whole mask when that is empty.
* An optional ``T_base_cam`` (4x4, maps camera-frame points to the robot base frame) re-expresses the
  pose in the base frame (``frame`` becomes ``"base"``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from graspsam.structures.grasps import Grasps


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels (OpenCV convention: integer coordinates are pixel centres)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not np.isfinite(value):
                raise ValueError(f"intrinsics {name} must be finite, got {value}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"intrinsics fx and fy must be positive, got fx={self.fx}, fy={self.fy}")

    @classmethod
    def from_any(cls, value: Any) -> CameraIntrinsics:
        """From a 3x3 K, a flat 9-list (``CameraInfo.k``), ``(fx, fy, cx, cy)`` or a dict with those keys."""
        if isinstance(value, CameraIntrinsics):
            return value
        try:
            return cls._from_numbers(value)
        except (OverflowError, TypeError) as exc:  # e.g. a 400-digit integer, or strings
            raise ValueError(f"intrinsics must be finite numbers: {exc}") from None

    @classmethod
    def _from_numbers(cls, value: Any) -> CameraIntrinsics:
        if isinstance(value, dict):
            if "K" in value or "k" in value:
                return cls.from_any(value.get("K", value.get("k")))
            try:
                return cls(*(float(value[k]) for k in ("fx", "fy", "cx", "cy")))
            except KeyError as exc:
                raise ValueError(f"intrinsics dict needs keys fx, fy, cx, cy (or K); missing {exc}") from None
        arr = np.asarray(value, dtype=np.float64)
        if arr.size == 4:
            fx, fy, cx, cy = arr.reshape(-1)
            return cls(float(fx), float(fy), float(cx), float(cy))
        if arr.size == 9:
            k = arr.reshape(3, 3)
            if not np.allclose(k[2], [0, 0, 1]) or abs(k[1, 0]) > 1e-9:
                raise ValueError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {k.tolist()}")
            if abs(k[0, 1]) > 1e-9:
                raise ValueError("K with a non-zero skew is not supported")
            return cls(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))
        raise ValueError(f"intrinsics must be a 3x3 K, 9 numbers, (fx, fy, cx, cy) or a dict; got {value!r}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def deproject(self, xy: np.ndarray, z: np.ndarray) -> np.ndarray:
        """(N, 2) pixels (u, v) at depths (N,) metres -> (N, 3) optical-frame points."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        z = np.asarray(z, dtype=np.float64).reshape(-1)
        u, v = xy[:, 0], xy[:, 1]
        return np.stack([(u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z], axis=1)

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) optical-frame points -> (N, 2) pixels (u, v)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        u = self.fx * p[:, 0] / p[:, 2] + self.cx
        v = self.fy * p[:, 1] / p[:, 2] + self.cy
        return np.stack([u, v], axis=1)

    def to_dict(self) -> dict[str, float]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}


@dataclass
class GraspPose:
    """One grasp as a 6-DoF pose. ``position`` (3,) m, ``quaternion`` (4,) xyzw, ``rotation`` (3, 3).

    ``valid`` is False when no valid depth was found for the grasp; its position is then NaN.
    """

    position: np.ndarray
    quaternion: np.ndarray
    rotation: np.ndarray
    width_m: float
    depth_m: float
    quality: float
    frame: str = "camera_optical"
    valid: bool = True
    pixel: dict[str, Any] = field(default_factory=dict)  # the planar grasp it came from

    @property
    def approach(self) -> np.ndarray:
        """Unit approach direction (the gripper z axis) in ``frame``."""
        return self.rotation[:, 2]

    @property
    def closing_axis(self) -> np.ndarray:
        """Unit closing direction (the gripper x axis) in ``frame``."""
        return self.rotation[:, 0]

    @property
    def matrix(self) -> np.ndarray:
        """4x4 homogeneous transform frame <- gripper."""
        t = np.eye(4)
        t[:3, :3] = self.rotation
        t[:3, 3] = self.position
        return t

    def pregrasp(self, standoff_m: float) -> np.ndarray:
        """The position ``standoff_m`` metres back along the approach direction."""
        return self.position - standoff_m * self.approach

    def to_dict(self) -> dict[str, Any]:
        def num(v: float) -> float | None:
            return None if not np.isfinite(v) else float(v)

        return {
            "frame": self.frame,
            "valid": self.valid,
            "position": [num(v) for v in self.position],
            "quaternion_xyzw": [float(v) for v in self.quaternion],
            "width_m": num(self.width_m),
            "depth_m": num(self.depth_m),
            "quality": float(self.quality),
            "pixel": self.pixel,
        }


def rotation_to_quaternion(r: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (x, y, z, w) with w >= 0 (Shepperd's method, stable everywhere)."""
    r = np.asarray(r, dtype=np.float64)
    trace = np.trace(r)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array([(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4])
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 0.0))
        q = np.empty(4)
        q[i] = s / 4
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
        q[3] = (r[k, j] - r[j, k]) / s
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> 3x3 rotation."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _check_rotation(r: np.ndarray, name: str) -> np.ndarray:
    r = np.asarray(r, dtype=np.float64)
    if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise ValueError(f"{name} must be a 3x3 rotation matrix (orthonormal, det +1)")
    return r


def _check_transform(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.shape != (4, 4) or not np.allclose(t[3], [0, 0, 0, 1]):
        raise ValueError(f"T_base_cam must be a 4x4 homogeneous transform, got shape {t.shape}")
    _check_rotation(t[:3, :3], "T_base_cam[:3, :3]")
    return t


def depth_to_metres(depth: np.ndarray, depth_scale: float = 1.0) -> np.ndarray:
    """``depth * depth_scale`` as float32 metres, with every invalid value (<= 0, NaN, inf) as NaN."""
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        raise ValueError(f"depth must be an (H, W) array, got shape {depth.shape}")
    if not (np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.integer)):
        raise ValueError(f"depth must be numeric, got dtype {depth.dtype}")
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(f"depth_scale must be positive, got {depth_scale}")
    metres = depth.astype(np.float32) * np.float32(depth_scale)
    metres[~np.isfinite(metres) | (metres <= 0)] = np.nan
    return metres


def robust_depth(
    depth_m: np.ndarray,
    center_xy: np.ndarray,
    mask: np.ndarray | None,
    window: int,
    fallback_radius: float | None = None,
) -> float:
    """Median valid depth inside ``mask`` within ``window`` px of the centre; NaN if there is none.

    Widens to ``fallback_radius`` (e.g. half the grasp opening) and then to the whole mask, because the
    pixel under the centre is often a hole in real depth images.
    """
    h, w = depth_m.shape
    col, row = round(float(center_xy[0])), round(float(center_xy[1]))
    radii = [window] + ([int(np.ceil(fallback_radius))] if fallback_radius else [])
    for r in radii:
        r0, r1 = max(row - r, 0), min(row + r + 1, h)
        c0, c1 = max(col - r, 0), min(col + r + 1, w)
        if r0 >= r1 or c0 >= c1:
            continue
        patch = depth_m[r0:r1, c0:c1]
        valid = np.isfinite(patch)
        if mask is not None:
            valid &= mask[r0:r1, c0:c1]
        if valid.any():
            return float(np.median(patch[valid]))
    if mask is not None:
        values = depth_m[mask & np.isfinite(depth_m)]
        if values.size:
            return float(np.median(values))
    return float("nan")


def grasps_to_poses(
    grasps: Grasps,
    depth: np.ndarray,
    intrinsics: Any,
    *,
    mask: np.ndarray | None = None,
    depth_scale: float = 1.0,
    window: int = 3,
    approach: np.ndarray | None = None,
    gripper_rotation: np.ndarray | None = None,
    T_base_cam: np.ndarray | None = None,
    depth_offset_m: float = 0.0,
) -> list[GraspPose]:
    """Lift planar grasps (original image pixels) to 6-DoF poses; see the module docstring for frames.

    Args:
        grasps: the grasps, ranked; one pose is returned per grasp, in the same order.
        depth: (H, W) depth image of the same size as the image the grasps refer to.
        intrinsics: K (3x3 or 9 numbers), (fx, fy, cx, cy), a dict or :class:`CameraIntrinsics`.
        mask: optional (H, W) bool object mask; depth is only read inside it.
        depth_scale: metres per depth unit (0.001 for millimetre ``uint16`` images).
        window: half-size in pixels of the window around the centre used for the depth median.
        approach: approach direction in the optical frame; default ``(0, 0, 1)`` (along the optical
            axis). The closing axis is the grasp axis made orthogonal to it.
        gripper_rotation: fixed 3x3 rotation applied on the right to match a robot's gripper frame.
        T_base_cam: optional 4x4 transform base <- camera; poses are then in the base frame.
        depth_offset_m: added to the measured depth (e.g. to grasp below the top surface).
    """
    k = CameraIntrinsics.from_any(intrinsics)
    depth_m = depth_to_metres(depth, depth_scale)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != depth_m.shape:
            raise ValueError(f"mask shape {mask.shape} does not match depth shape {depth_m.shape}")
    if window < 0:
        raise ValueError(f"window must be >= 0, got {window}")
    a = np.array([0.0, 0.0, 1.0]) if approach is None else np.asarray(approach, dtype=np.float64).reshape(3)
    if not np.isfinite(a).all() or np.linalg.norm(a) < 1e-9:
        raise ValueError(f"approach must be a non-zero 3-vector, got {approach!r}")
    a = a / np.linalg.norm(a)
    g_rot = np.eye(3) if gripper_rotation is None else _check_rotation(gripper_rotation, "gripper_rotation")
    t_base = None if T_base_cam is None else _check_transform(T_base_cam)

    poses: list[GraspPose] = []
    for i in range(len(grasps)):
        center = grasps.center[i]
        theta = float(grasps.angle[i])
        width_px = float(grasps.width[i])
        z = robust_depth(depth_m, center, mask, window, fallback_radius=width_px / 2) + depth_offset_m
        valid = bool(np.isfinite(z) and z > 0)
        closing = np.array([np.cos(theta), -np.sin(theta), 0.0])
        closing = closing - a * (closing @ a)
        if np.linalg.norm(closing) < 1e-6:
            raise ValueError(f"grasp {i}: the approach direction is parallel to the closing axis")
        closing /= np.linalg.norm(closing)
        rot = np.stack([closing, np.cross(a, closing), a], axis=1) @ g_rot
        if valid:
            position = k.deproject(center[None], np.array([z]))[0]
            # Width in metres from the two jaw tips deprojected at the grasp depth: exact for fx != fy.
            half = grasps.axis[i] * width_px / 2
            tips = k.deproject(np.stack([center - half, center + half]), np.array([z, z]))
            width_m = float(np.linalg.norm(tips[1] - tips[0]))
        else:
            position = np.full(3, np.nan)
            width_m = float("nan")
        frame = "camera_optical"
        if t_base is not None:
            position = t_base[:3, :3] @ position + t_base[:3, 3]
            rot = t_base[:3, :3] @ rot
            frame = "base"
        poses.append(
            GraspPose(
                position=position,
                quaternion=rotation_to_quaternion(rot),
                rotation=rot,
                width_m=width_m,
                depth_m=z,
                quality=float(grasps.quality[i]),
                frame=frame,
                valid=valid,
                pixel={
                    "center": [float(center[0]), float(center[1])],
                    "angle": theta,
                    "width": width_px,
                    "jaw": float(grasps.jaw[i]),
                },
            )
        )
    return poses
