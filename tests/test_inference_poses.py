"""Pose maths against hand-computed numbers (pinhole, ROS optical frame, quaternions xyzw)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from graspsam.inference.poses import (
    CameraIntrinsics,
    grasps_to_poses,
    quaternion_to_rotation,
    robust_depth,
    rotation_to_quaternion,
)
from graspsam.structures.grasps import Grasps

K = [[600.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]


def _scene() -> tuple[np.ndarray, np.ndarray]:
    depth = np.full((480, 640), 0.5, np.float32)  # a nearer surface everywhere ...
    mask = np.zeros((480, 640), bool)
    mask[250:330, 380:460] = True
    depth[mask] = 0.8  # ... except the object, at 0.8 m
    depth[290, 420] = 0.0  # a hole right under the grasp centre
    depth[289, 421] = np.nan
    return depth, mask


def test_known_grasp_gives_hand_computed_pose() -> None:
    depth, mask = _scene()
    grasp = Grasps([[420.0, 290.0]], math.radians(30), 60.0, 30.0, 0.9)
    (pose,) = grasps_to_poses(grasp, depth, K, mask=mask)
    # Z from the mask (not the 0.5 m surface, not the hole); X = (u - cx) Z / fx, Y = (v - cy) Z / fy.
    assert pose.valid and pose.frame == "camera_optical"
    np.testing.assert_allclose(pose.position, [100 * 0.8 / 600, 50 * 0.8 / 500, 0.8], atol=1e-6)
    # Closing axis (cos 30°, -sin 30°, 0), approach +z: R = Rz(-30°), q = (0, 0, -sin 15°, cos 15°).
    np.testing.assert_allclose(pose.closing_axis, [math.sqrt(3) / 2, -0.5, 0], atol=1e-9)
    np.testing.assert_allclose(pose.approach, [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(
        pose.quaternion, [0, 0, -math.sin(math.radians(15)), math.cos(math.radians(15))], atol=1e-9
    )
    # Jaw tips 30 px either side along the axis: dx = 60 cos30 px, dy = 60 sin30 px at 0.8 m.
    dx, dy = 60 * math.sqrt(3) / 2 * 0.8 / 600, 30 * 0.8 / 500
    assert pose.width_m == pytest.approx(math.hypot(dx, dy), rel=1e-6)  # float32 depth
    assert pose.quality == pytest.approx(0.9)
    assert pose.pixel["center"] == [420.0, 290.0]


def test_depth_scale_and_uint16_millimetres() -> None:
    depth, mask = _scene()
    raw = np.nan_to_num(depth * 1000).astype(np.uint16)  # 0 = invalid, as RealSense / ROS 16UC1
    grasp = Grasps([[420.0, 290.0]], 0.0, 40.0, 20.0, 1.0)
    (a,) = grasps_to_poses(grasp, depth, K, mask=mask)
    (b,) = grasps_to_poses(grasp, raw, K, mask=mask, depth_scale=0.001)
    np.testing.assert_allclose(a.position, b.position, atol=1e-6)
    assert b.width_m == pytest.approx(40 * 0.8 / 600, abs=1e-6)  # angle 0: along x only


def test_base_transform() -> None:
    depth, mask = _scene()
    grasp = Grasps([[420.0, 290.0]], math.radians(30), 60.0, 30.0, 1.0)
    # Camera 1 m above the base origin + 0.5 m in x, looking straight down (Rx(pi)).
    t = np.array([[1, 0, 0, 0.5], [0, -1, 0, 0], [0, 0, -1, 1.0], [0, 0, 0, 1]], dtype=float)
    (pose,) = grasps_to_poses(grasp, depth, K, mask=mask, T_base_cam=t)
    np.testing.assert_allclose(pose.position, [0.5 + 100 * 0.8 / 600, -50 * 0.8 / 500, 0.2], atol=1e-6)
    np.testing.assert_allclose(pose.approach, [0, 0, -1], atol=1e-9)  # the hand moves down
    assert pose.frame == "base"
    np.testing.assert_allclose(quaternion_to_rotation(pose.quaternion), pose.rotation, atol=1e-9)
    np.testing.assert_allclose(pose.pregrasp(0.1), pose.position + np.array([0, 0, 0.1]), atol=1e-9)


def test_gripper_rotation_and_custom_approach() -> None:
    depth, _ = _scene()
    grasp = Grasps([[320.0, 240.0]], 0.0, 10.0, 5.0, 1.0)
    swap = np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]], dtype=float)  # gripper y = closing axis
    (pose,) = grasps_to_poses(grasp, depth, K, gripper_rotation=swap)
    np.testing.assert_allclose(pose.rotation[:, 1], [1, 0, 0], atol=1e-9)
    tilted = np.array([0.0, 1.0, 1.0])
    (pose,) = grasps_to_poses(grasp, depth, K, approach=tilted)
    np.testing.assert_allclose(pose.approach, tilted / np.linalg.norm(tilted), atol=1e-9)
    assert abs(pose.closing_axis @ pose.approach) < 1e-9
    with pytest.raises(ValueError, match="parallel"):
        grasps_to_poses(grasp, depth, K, approach=[1, 0, 0])


def test_no_valid_depth_is_reported_invalid() -> None:
    depth = np.zeros((480, 640), np.float32)
    (pose,) = grasps_to_poses(Grasps([[10.0, 10.0]], 0.0, 10.0, 5.0, 1.0), depth, K)
    assert not pose.valid and np.isnan(pose.position).all()
    assert pose.to_dict()["position"] == [None, None, None]  # JSON-safe


def test_robust_depth_widens_search() -> None:
    d = np.full((50, 50), np.nan, np.float32)
    d[10, 40] = 1.0
    mask = np.ones((50, 50), bool)
    assert robust_depth(d, np.array([20.0, 20.0]), mask, window=2) == pytest.approx(1.0)  # whole mask
    assert np.isnan(robust_depth(d, np.array([20.0, 20.0]), None, window=2))


def test_quaternion_round_trip_random_rotations() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        r = quaternion_to_rotation(q)
        q2 = rotation_to_quaternion(r)
        assert q2[3] >= 0
        np.testing.assert_allclose(quaternion_to_rotation(q2), r, atol=1e-9)
        np.testing.assert_allclose(np.abs(q2 @ q), 1.0, atol=1e-9)


def test_intrinsics_parsing_and_projection() -> None:
    k = CameraIntrinsics.from_any(K)
    assert CameraIntrinsics.from_any(np.asarray(K).reshape(-1)) == k
    assert CameraIntrinsics.from_any([600, 500, 320, 240]) == k
    assert CameraIntrinsics.from_any({"fx": 600, "fy": 500, "cx": 320, "cy": 240}) == k
    pts = np.array([[0.1, -0.2, 0.9], [0.0, 0.0, 2.0]])
    np.testing.assert_allclose(k.deproject(k.project(pts), pts[:, 2]), pts, atol=1e-12)
    with pytest.raises(ValueError, match="fx and fy must be positive"):
        CameraIntrinsics(0, 1, 0, 0)
    with pytest.raises(ValueError, match="K must be"):
        CameraIntrinsics.from_any([[1, 0, 0], [0, 1, 0], [1, 0, 1]])
    with pytest.raises(ValueError, match="intrinsics must be"):
        CameraIntrinsics.from_any([1, 2, 3])


def test_bad_inputs() -> None:
    g = Grasps([[1.0, 1.0]], 0.0, 1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="depth must be an"):
        grasps_to_poses(g, np.zeros((2, 2, 2)), K)
    with pytest.raises(ValueError, match="depth_scale"):
        grasps_to_poses(g, np.ones((4, 4)), K, depth_scale=0)
    with pytest.raises(ValueError, match="mask shape"):
        grasps_to_poses(g, np.ones((4, 4)), K, mask=np.ones((3, 3), bool))
    with pytest.raises(ValueError, match="T_base_cam"):
        grasps_to_poses(g, np.ones((4, 4)), K, T_base_cam=np.eye(3))
    with pytest.raises(ValueError, match="rotation"):
        grasps_to_poses(g, np.ones((4, 4)), K, T_base_cam=np.diag([2.0, 1, 1, 1]))
