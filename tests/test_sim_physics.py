"""The simulated gripper on primitive boxes, the camera geometry and the object split rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("pybullet")

from graspsam.sim.camera import look_at, sample_camera, top_down_camera
from graspsam.sim.gripper import Gripper, GripperConfig, world_grasp_from_pixels
from graspsam.sim.objects import (
    ObjectSpec,
    everyday_objects,
    random_urdf_objects,
    random_urdf_split,
    user_object,
)
from graspsam.sim.world import HeightMap, PlacedObject, World
from graspsam.structures.grasps import Grasps

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def world():
    w = World()
    yield w
    w.close()


def _box_scene(world: World, half: tuple[float, float, float]):
    """A box resting at the origin, rendered from straight above at 160 px."""
    world.reset()
    c, pb = world.client, world.pb
    col = c.createCollisionShape(pb.GEOM_BOX, halfExtents=list(half))
    vis = c.createVisualShape(pb.GEOM_BOX, halfExtents=list(half), rgbaColor=[0, 0, 1, 1])
    body = c.createMultiBody(0.1, col, vis, [0, 0, half[2] + 1e-3])
    c.changeDynamics(body, -1, lateralFriction=1.0)
    world.objects.append(PlacedObject(None, body))  # type: ignore[arg-type]
    world.settle()
    camera = top_down_camera(160)
    rendering = world.render(camera)
    return body, rendering, HeightMap.from_rendering(rendering)


def _try(world, body, rendering, hm, xy, angle, opening_m, top):
    """Execute a pixel grasp centred above world point ``xy`` with an opening in metres."""
    cam = rendering.camera
    px = cam.project(np.array([[xy[0], xy[1], top]]))[0]
    f = cam.intrinsics[0, 0]
    depth = cam.position[2] - top
    grasp = Grasps(px[None], angle, opening_m * f / depth, 10.0, 1.0)
    wg = world_grasp_from_pixels(grasp, rendering.depth, cam, hm)[0]
    world.restore_settled()
    gripper = Gripper(world)
    return wg, gripper.execute(wg, target=body)


def test_grasp_across_the_middle_of_a_small_box_succeeds(world):
    body, r, hm = _box_scene(world, (0.025, 0.04, 0.025))
    wg, out = _try(world, body, r, hm, (0.0, 0.0), 0.0, 0.08, 0.05)
    assert abs(wg.opening - 0.08) < 2e-3 and abs(wg.x) < 2e-3 and abs(wg.surface_z - 0.05) < 2e-3
    assert out.success and out.reason == "lifted" and out.lifted == [body] and out.held == [body]


def test_grasp_beside_the_object_fails(world):
    body, r, hm = _box_scene(world, (0.025, 0.04, 0.025))
    # 12 cm to the side: the fingers close on the table.
    _, out = _try(world, body, r, hm, (0.12, 0.0), 0.0, 0.08, 0.0)
    assert not out.success and out.reason == "not_lifted" and out.lifted == []


def test_grasp_wider_than_the_gripper_fails(world):
    # 18 cm long box: closing along its length needs more than the 14 cm maximum opening.
    body, r, hm = _box_scene(world, (0.02, 0.09, 0.02))
    wg, out = _try(world, body, r, hm, (0.0, 0.0), math.pi / 2, 0.20, 0.04)
    assert wg.opening > GripperConfig().max_opening
    assert out.commanded_opening == pytest.approx(GripperConfig().max_opening)
    assert not out.success and out.contact_stop  # a finger landed on the box
    # The same box across its 4 cm side is graspable: the failure is the width, not the box.
    _, ok = _try(world, body, r, hm, (0.0, 0.0), 0.0, 0.07, 0.04)
    assert ok.success


def test_wrong_object_is_reported(world):
    body, r, hm = _box_scene(world, (0.025, 0.04, 0.025))
    _, out = _try(world, body, r, hm, (0.0, 0.0), 0.0, 0.08, 0.05)
    assert out.success
    world.restore_settled()
    wg = world_grasp_from_pixels(
        Grasps(r.camera.project(np.array([[0, 0, 0.05]])), 0.0, 60.0, 10.0, 1.0), r.depth, r.camera, hm)[0]
    other = Gripper(world).execute(wg, target=body + 100)  # a body that is not the one lifted
    assert not other.success and other.reason == "wrong_object"


def test_grasp_outside_the_image_is_refused(world):
    _, r, hm = _box_scene(world, (0.025, 0.04, 0.025))
    with pytest.raises(ValueError, match="outside the 160x160 image"):
        world_grasp_from_pixels(Grasps(np.array([[170.0, 20.0]]), 0.0, 30.0, 8.0, 1.0), r.depth, r.camera, hm)


def test_camera_projection_round_trip_and_depth():
    rng = np.random.default_rng(3)
    cam = sample_camera(rng, 96)
    pts = np.c_[rng.uniform(-0.1, 0.1, (20, 2)), rng.uniform(0, 0.1, 20)]
    px = cam.project(pts)
    depth = (np.linalg.inv(cam.pose) @ np.c_[pts, np.ones(20)].T)[2]
    np.testing.assert_allclose(cam.backproject(px, depth), pts, atol=1e-9)
    np.testing.assert_allclose(cam.intersect_plane(px, pts[:, 2]), pts, atol=1e-9)
    with pytest.raises(ValueError, match="parallel"):
        look_at(np.array([0, 0, 1.0]), np.zeros(3), np.array([0, 0, 1.0]))


def test_rendered_depth_and_mask_match_the_geometry(world):
    body, r, _ = _box_scene(world, (0.03, 0.03, 0.02))
    cam = r.camera
    assert r.rgb.shape == (160, 160, 3) and r.rgb.dtype == np.uint8
    centre = cam.project(np.array([[0.0, 0.0, 0.04]]))[0].astype(int)
    assert r.segmentation[centre[1], centre[0]] == body
    assert r.depth[centre[1], centre[0]] == pytest.approx(0.7 - 0.04, abs=2e-3)
    assert r.depth[2, 2] == pytest.approx(0.7, abs=2e-3)  # the table corner
    # The mask's size matches the box: 6 cm at 0.66 m.
    side_px = 0.06 * cam.intrinsics[0, 0] / 0.66
    assert abs(r.mask(body).sum() - side_px**2) / side_px**2 < 0.15


def test_base_new_split_rule():
    assert random_urdf_split(0) == "base" and random_urdf_split(7) == "new"
    assert random_urdf_split(999) == "new" and random_urdf_split(996) == "base"
    base, new = random_urdf_objects("base"), random_urdf_objects("new")
    assert (len(base), len(new)) == (700, 300)
    assert not {o.name for o in base} & {o.name for o in new}
    assert all(o.split == "new" for o in everyday_objects())
    with pytest.raises(ValueError, match="random_urdfs id"):
        random_urdf_split(1000)
    with pytest.raises(ValueError, match="split"):
        random_urdf_objects("seen")


def test_user_objects(tmp_path, world):
    obj = tmp_path / "my_box.obj"
    obj.write_text("".join(f"v {x} {y} {z}\n" for x in (-.02, .02) for y in (-.02, .02) for z in (0, .04))
                   + "f 1 2 4 3\nf 5 6 8 7\nf 1 2 6 5\nf 3 4 8 7\nf 1 3 7 5\nf 2 4 8 6\n")
    spec = user_object(obj, split="base")
    assert spec.name == "my-box" and spec.kind == "obj"
    world.reset()
    body = world.add_object(spec, [0, 0, 0.1], [0, 0, 0, 1])
    world.settle()
    assert world.pose(body)[0][2] < 0.05  # it fell onto the table
    with pytest.raises(FileNotFoundError):
        user_object(tmp_path / "missing.urdf")
    (tmp_path / "part.stl").write_text("solid x\n")
    with pytest.raises(ValueError, match=r"must be \.urdf or \.obj"):
        user_object(tmp_path / "part.stl")
    with pytest.raises(ValueError, match="contain no '_'"):
        ObjectSpec("a_b", obj, "base", "x", "user")


def test_tools_are_seeded_split_by_id_and_lie_on_the_table(tmp_path, monkeypatch, world):
    from graspsam.sim import tools
    from graspsam.sim.objects import object_set, tool_object, tool_split

    monkeypatch.setenv("GRASPSAM_CACHE", str(tmp_path))
    assert tools.tool_urdf(42) == tools.tool_urdf(42) and tools.tool_urdf(42) != tools.tool_urdf(43)
    assert tools.tool_kind(5) == "brush" and tools.tool_parts(8)[0] == "marker"
    assert [tool_split(i) for i in (0, 6, 7, 19)] == ["base", "base", "new", "new"]
    base, new = object_set("tools", "base"), object_set("tools", "new")
    assert (len(base), len(new)) == (350, 150) and not {o.name for o in base} & {o.name for o in new}
    with pytest.raises(ValueError, match="tool id"):
        tool_split(tools.NUM_TOOLS)
    spec = tool_object(5)
    assert spec.path.parent == tmp_path / "sim_objects" / f"tools-v{tools.TOOL_VERSION}"
    assert spec.path.read_text() == tools.tool_urdf(5) and spec.source == "tools" and spec.text == "brush"
    # A stale or damaged cached file is written again rather than loaded.
    spec.path.write_text("<robot/>")
    assert tool_object(5).path.read_text() == tools.tool_urdf(5)

    # The head is the heavier end: the centre of mass (the link frame) sits off the handle's middle,
    # towards the head, and the tool comes to rest lying on the table.
    _, parts = tools.tool_parts(5)
    lo = min(p.centre[0] - p.extents[0] / 2 for p in parts)
    hi = max(p.centre[0] + p.extents[0] / 2 for p in parts)
    mass, com, _ = tools._inertial(parts)
    assert com[0] > (lo + hi) / 2 and spec.mass == mass
    assert tools._MASS_RANGE[0] <= mass <= tools._MASS_RANGE[1]
    world.reset()
    body = world.add_object(spec, [0, 0, 0.1], [0, 0, 0, 1])
    world.settle()
    (x0, y0, _), (x1, y1, z1) = world.aabb(body)
    assert z1 < 0.06 and max(x1 - x0, y1 - y0) > 0.1  # lying, not standing on its end
