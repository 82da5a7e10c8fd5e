"""The simulated camera: a pinhole with OpenCV-style intrinsics looking at the table, its pose and
the seeded randomisation of height, tilt and field of view that scenes are annotated with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np


# ------------------------------------------------------------------------------------------------
# Camera
# ------------------------------------------------------------------------------------------------
@dataclass
class Camera:
    """A pinhole camera: image size, vertical field of view, clipping planes and pose."""

    width: int
    height: int
    fov_deg: float
    pose: np.ndarray  # (4, 4) camera-to-world, OpenCV axes
    near: float = 0.05
    far: float = 3.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if not 1.0 < self.fov_deg < 170.0:
            raise ValueError(f"camera fov_deg must be in (1, 170), got {self.fov_deg}")
        self.pose = np.asarray(self.pose, dtype=np.float64).reshape(4, 4)

    @property
    def intrinsics(self) -> np.ndarray:
        f = (self.height / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])

    @property
    def position(self) -> np.ndarray:
        return self.pose[:3, 3].copy()

    def view_matrix(self) -> list[float]:
        """Bullet's (OpenGL, column-major) world-to-eye matrix."""
        world_to_cam = np.linalg.inv(self.pose)
        # OpenGL eye axes are x right, y up, z backwards: flip y and z of the OpenCV frame.
        gl = np.diag([1.0, -1.0, -1.0, 1.0]) @ world_to_cam
        return gl.T.reshape(-1).tolist()

    def projection_matrix(self) -> list[float]:
        aspect = self.width / self.height
        t = 1.0 / math.tan(math.radians(self.fov_deg) / 2.0)
        n, f = self.near, self.far
        m = np.array(
            [
                [t / aspect, 0, 0, 0],
                [0, t, 0, 0],
                [0, 0, (f + n) / (n - f), 2 * f * n / (n - f)],
                [0, 0, -1, 0],
            ]
        )
        return m.T.reshape(-1).tolist()

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> pixel coordinates (N, 2) (x, y)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cam = (np.linalg.inv(self.pose) @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
        if (cam[:, 2] <= 0).any():
            raise ValueError("cannot project points behind the camera")
        uv = (self.intrinsics @ cam.T).T
        return uv[:, :2] / uv[:, 2:3]

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit ray directions (N, 3) in the world frame through pixel coordinates (N, 2)."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        k_inv = np.linalg.inv(self.intrinsics)
        d_cam = (k_inv @ np.c_[px, np.ones(len(px))].T).T
        d = (self.pose[:3, :3] @ d_cam.T).T
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def backproject(self, pixels: np.ndarray, depth: np.ndarray | float) -> np.ndarray:
        """World points (N, 3) of pixels (N, 2) at depths (N,) along the optical axis."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        z = np.broadcast_to(np.asarray(depth, dtype=np.float64), (len(px),))
        k_inv = np.linalg.inv(self.intrinsics)
        cam = (k_inv @ np.c_[px, np.ones(len(px))].T).T * z[:, None]
        return (self.pose @ np.c_[cam, np.ones(len(px))].T).T[:, :3]

    def intersect_plane(self, pixels: np.ndarray, z: float | np.ndarray) -> np.ndarray:
        """World points where the rays through ``pixels`` meet the horizontal plane(s) ``z``."""
        d = self.rays(pixels)
        o = self.position
        z = np.broadcast_to(np.asarray(z, dtype=np.float64), (len(d),))
        if (np.abs(d[:, 2]) < 1e-9).any():
            raise ValueError("a camera ray is parallel to the table")
        s = (z - o[2]) / d[:, 2]
        return o[None] + s[:, None] * d

    def point_cloud(self, depth: np.ndarray) -> np.ndarray:
        """(H, W, 3) world points of a depth image (NaN where the depth is NaN)."""
        h, w = depth.shape
        xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        pts = self.backproject(np.stack([xs.ravel(), ys.ravel()], 1), depth.ravel())
        return pts.reshape(h, w, 3)

    def to_dict(self) -> dict[str, Any]:
        return {
            "width": self.width,
            "height": self.height,
            "fov_deg": self.fov_deg,
            "near": self.near,
            "far": self.far,
            "intrinsics": self.intrinsics.tolist(),
            "pose_camera_to_world": self.pose.tolist(),
            "convention": "OpenCV camera axes (x right, y down, z forward); pixel origin at the "
            "top-left corner; depth along the optical axis in metres",
        }



def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) of a camera at ``eye`` looking at ``target``.

    ``up`` is the world direction that appears at the top of the image.
    """
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    up_perp = up - np.dot(up, z) * z
    if np.linalg.norm(up_perp) < 1e-9:
        raise ValueError("camera up vector is parallel to the viewing direction")
    y = -up_perp / np.linalg.norm(up_perp)
    x = np.cross(y, z)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose



@dataclass
class CameraRandomization:
    """Ranges of the camera randomisation (a near-top-down view, as in Jacquard / a wrist camera)."""

    distance: tuple[float, float] = (0.55, 0.70)  # metres from the look-at point
    max_tilt_deg: float = 10.0  # angle between the optical axis and the vertical
    target_jitter: float = 0.02  # metres, look-at point around the table centre
    fov_deg: float = 45.0



def sample_camera(
    rng: np.random.Generator,
    width: int,
    height: int | None = None,
    randomization: CameraRandomization | None = None,
    center: tuple[float, float] = (0.0, 0.0),
) -> Camera:
    r = randomization or CameraRandomization()
    height = height or width
    target = np.array([center[0], center[1], 0.0]) + np.r_[rng.uniform(-1, 1, 2) * r.target_jitter, 0.0]
    dist = rng.uniform(*r.distance)
    tilt = math.radians(rng.uniform(0.0, r.max_tilt_deg))
    azimuth = rng.uniform(0, 2 * math.pi)
    roll = rng.uniform(0, 2 * math.pi)  # in-image rotation: any grasp angle is equally likely
    eye = target + dist * np.array([math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth),
                                    math.cos(tilt)])
    up = np.array([math.cos(roll), math.sin(roll), 0.0])
    return Camera(width, height, r.fov_deg, look_at(eye, target, up))



def top_down_camera(width: int, height: int | None = None, distance: float = 0.7,
                    fov_deg: float = 45.0, center: tuple[float, float] = (0.0, 0.0)) -> Camera:
    """A camera straight above ``center``, image x along world +x, image y along world -y."""
    target = np.array([center[0], center[1], 0.0])
    return Camera(width, height or width, fov_deg,
                  look_at(target + np.array([0.0, 0.0, distance]), target, np.array([0.0, 1.0, 0.0])))
