"""A simulated parallel-jaw gripper and top-down grasp execution.

The gripper is built from primitives (no mesh files): a palm box and two box fingers on prismatic
joints, the palm driven by a fixed constraint whose target moves along the planned path. Parameters
default to the measured setup of the feasibility study (``sim_feasibility.md``): Robotiq 2F-140-class
0.14 m maximum opening, 40 N finger force, approach 0.15 m/s stopping at 15 N, fingertips 4.5 cm below
the surface at the grasp centre (but at least 6 mm above the table), lift 0.2 m, hold 1 s.

A trial is **positive** when the object rose by more than ``success_rise`` (0.15 m of the 0.2 m lift)
and still touches both fingers after the hold.

A pixel grasp (``Grasps`` row) maps to a :class:`WorldGrasp` through the rendered depth
(:func:`world_grasp_from_pixels`): the centre is back-projected on the visible surface and the two
ends of the opening on the horizontal plane through it, so the opening in metres is measured where the
fingers close.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from graspsam.sim.camera import Camera
from graspsam.sim.world import HeightMap, World
from graspsam.structures.grasps import Grasps


@dataclass
class GripperConfig:
    max_opening: float = 0.14  # metres between the finger pads (Robotiq 2F-140)
    finger_width: float = 0.024  # across the closing axis: the "jaw" of a grasp rectangle
    finger_thickness: float = 0.012  # along the closing axis
    finger_length: float = 0.08
    palm_height: float = 0.02
    palm_width: float = 0.04
    palm_mass: float = 0.5
    finger_mass: float = 0.05
    finger_force: float = 40.0  # N
    finger_friction: float = 1.0
    closing_speed: float = 0.1  # m/s per finger
    position_gain: float = 0.3
    palm_force: float = 300.0  # N, the constraint that moves the palm


@dataclass
class TrialConfig:
    approach_speed: float = 0.15  # m/s
    approach_stop_force: float = 15.0  # N: the gripper stops descending when pushed harder
    grip_depth: float = 0.045  # fingertips this far below the surface at the grasp centre
    floor_clearance: float = 0.006  # ... but at least this far above the table
    start_clearance: float = 0.02  # start this far above the tallest object
    max_close_time: float = 1.2  # s
    lift_height: float = 0.2  # m (the paper's 20 cm)
    lift_speed: float = 0.15  # m/s
    hold_time: float = 1.0  # s
    success_rise: float = 0.15  # m the object must have risen
    early_abort: bool = True  # stop a trial early once nothing follows the lifting fingers


@dataclass
class WorldGrasp:
    """A top-down grasp in the world: centre xy, surface height there, closing direction, opening."""

    x: float
    y: float
    surface_z: float
    yaw: float  # radians, direction of the closing axis in the world xy plane
    opening: float  # metres

    def fingertip_z(self, trial: TrialConfig) -> float:
        return max(self.surface_z - trial.grip_depth, trial.floor_clearance)

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}


@dataclass
class GraspOutcome:
    success: bool  # the target rose and is held by both fingers (see ``execute``)
    reason: str  # "lifted" | "not_lifted" | "dropped" | "wrong_object" | "no_target"
    lifted: list[int] = field(default_factory=list)  # bodies that rose by more than success_rise
    held: list[int] = field(default_factory=list)  # bodies touching both fingers at the end
    rise: dict[int, float] = field(default_factory=dict)
    commanded_opening: float = 0.0
    contact_stop: bool = False  # the approach stopped early on contact
    steps: int = 0
    gripped: list[int] = field(default_factory=list)  # bodies touching both fingers once closed

    def to_dict(self) -> dict[str, Any]:
        return {
            "success": self.success, "reason": self.reason, "lifted": self.lifted, "held": self.held,
            "gripped": self.gripped, "commanded_opening": self.commanded_opening,
            "contact_stop": self.contact_stop, "steps": self.steps,
        }


class Gripper:
    """A parallel-jaw gripper living in a :class:`World`; parked far away between trials."""

    PARK = (0.0, 0.0, 5.0)

    def __init__(self, world: World, config: GripperConfig | None = None,
                 trial: TrialConfig | None = None) -> None:
        self.world = world
        self.config = config or GripperConfig()
        self.trial = trial or TrialConfig()
        if self.config.max_opening <= 0 or self.config.finger_force <= 0:
            raise ValueError("gripper max_opening and finger_force must be positive")
        self.body, self.constraint = self._build()

    # --- construction ----------------------------------------------------------------------------
    def _build(self) -> tuple[int, int]:
        c, pb, g = self.world.client, self.world.pb, self.config
        palm_len = g.max_opening + 2 * g.finger_thickness + 0.01
        palm_col = c.createCollisionShape(pb.GEOM_BOX, halfExtents=[palm_len / 2, g.palm_width / 2,
                                                                      g.palm_height / 2])
        palm_vis = c.createVisualShape(pb.GEOM_BOX, halfExtents=[palm_len / 2, g.palm_width / 2,
                                                                   g.palm_height / 2],
                                       rgbaColor=[0.3, 0.3, 0.3, 1])
        half = [g.finger_thickness / 2, g.finger_width / 2, g.finger_length / 2]
        f_col = c.createCollisionShape(pb.GEOM_BOX, halfExtents=half)
        f_vis = c.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.8, 0.1, 0.1, 1])
        x0 = g.max_opening / 2 + g.finger_thickness / 2  # finger centre when fully open
        z0 = -(g.palm_height / 2 + g.finger_length / 2)
        body = c.createMultiBody(
            baseMass=g.palm_mass,
            baseCollisionShapeIndex=palm_col,
            baseVisualShapeIndex=palm_vis,
            basePosition=list(self.PARK),
            linkMasses=[g.finger_mass, g.finger_mass],
            linkCollisionShapeIndices=[f_col, f_col],
            linkVisualShapeIndices=[f_vis, f_vis],
            linkPositions=[[-x0, 0, z0], [x0, 0, z0]],
            linkOrientations=[[0, 0, 0, 1]] * 2,
            linkInertialFramePositions=[[0, 0, 0]] * 2,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2,
            linkParentIndices=[0, 0],
            linkJointTypes=[pb.JOINT_PRISMATIC] * 2,
            # Positive joint motion moves each finger inwards.
            linkJointAxis=[[1, 0, 0], [-1, 0, 0]],
        )
        for link in (0, 1):
            c.changeDynamics(body, link, lateralFriction=g.finger_friction, frictionAnchor=1,
                             spinningFriction=0.002)
        cid = c.createConstraint(body, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], list(self.PARK))
        c.changeConstraint(cid, maxForce=g.palm_force)
        return body, cid

    # --- helpers ---------------------------------------------------------------------------------
    def _palm_z(self, fingertip_z: float) -> float:
        return fingertip_z + self.config.finger_length + self.config.palm_height / 2

    def _set_pose(self, xyz: np.ndarray, orn: list[float], reset: bool = False) -> None:
        c = self.world.client
        if reset:
            c.resetBasePositionAndOrientation(self.body, list(map(float, xyz)), orn)
            c.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0])
        c.changeConstraint(self.constraint, jointChildPivot=list(map(float, xyz)),
                           jointChildFrameOrientation=orn, maxForce=self.config.palm_force)

    def _finger_targets(self, q: float) -> None:
        c, pb, g = self.world.client, self.world.pb, self.config
        for j in (0, 1):
            c.setJointMotorControl2(self.body, j, pb.POSITION_CONTROL, targetPosition=q,
                                    force=g.finger_force, positionGain=g.position_gain,
                                    maxVelocity=g.closing_speed)

    def _contact_force(self) -> float:
        return float(sum(pt[9] for pt in self.world.client.getContactPoints(bodyA=self.body)))

    def _touching(self, link: int) -> set[int]:
        return {pt[2] for pt in self.world.client.getContactPoints(bodyA=self.body, linkIndexA=link)}

    def park(self) -> None:
        self._set_pose(np.array(self.PARK), [0, 0, 0, 1], reset=True)
        for j in (0, 1):
            self.world.client.resetJointState(self.body, j, 0.0)

    # --- the trial -------------------------------------------------------------------------------
    def execute(self, grasp: WorldGrasp, target: int | None = None) -> GraspOutcome:
        """Approach, close, lift and hold; the world is left as the trial ends (restore it yourself).

        The commanded opening is clipped to the gripper's maximum, as a real gripper would be: a grasp
        on an object wider than ``max_opening`` then lands a finger on the object and fails.
        ``target`` (a body id) decides success; with ``None`` the trial succeeds when exactly one
        object is lifted and held.
        """
        world, c, g, t = self.world, self.world.client, self.config, self.trial
        dt = world.physics.time_step
        opening = float(np.clip(grasp.opening, 0.0, g.max_opening))
        q_open = (g.max_opening - opening) / 2
        orn = list(c.getQuaternionFromEuler([0, 0, grasp.yaw]))
        tops = [world.aabb(o.body)[1][2] for o in world.objects]
        tip_goal = grasp.fingertip_z(t)
        tip_start = max([*tops, tip_goal]) + t.start_clearance
        pos = np.array([grasp.x, grasp.y, self._palm_z(tip_start)])
        self._set_pose(pos, orn, reset=True)
        for j in (0, 1):
            c.resetJointState(self.body, j, q_open)
        self._finger_targets(q_open)
        steps = 0

        # Approach: move the constraint target down; stop early if pushed (a finger on an object).
        goal_z = self._palm_z(tip_goal)
        dz = t.approach_speed * dt
        contact_stop = False
        while pos[2] > goal_z + 1e-9:
            pos[2] = max(goal_z, pos[2] - dz)
            self._set_pose(pos, orn)
            world.step()
            steps += 1
            if self._contact_force() > t.approach_stop_force:
                contact_stop = True
                break
        # Let the palm catch up with its target before closing.
        world.step(10)
        steps += 10

        # Close until the fingers stop moving.
        q_closed = g.max_opening / 2
        self._finger_targets(q_closed)
        prev = np.array([c.getJointState(self.body, j)[0] for j in (0, 1)])
        close_steps = int(t.max_close_time / dt)
        for k in range(0, close_steps, 8):
            world.step(8)
            steps += 8
            q = np.array([c.getJointState(self.body, j)[0] for j in (0, 1)])
            if k > 16 and np.abs(q - prev).max() < 2e-5:
                break
            prev = q
        bodies = {o.body for o in world.objects}
        gripped = sorted(self._touching(0) & self._touching(1) & bodies)

        # Lift and hold. A quarter of the way up, a trial where nothing follows the fingers (no object
        # rose by 40% of the palm's rise) can only fail: it stops there, which saves most of the time
        # of failed trials without changing any outcome.
        lift_steps = int(t.lift_height / (t.lift_speed * dt))
        checkpoint = lift_steps // 4
        start_z = {o.body: float(world.pose(o.body)[0][2]) for o in world.objects}
        aborted = False
        for k in range(lift_steps):
            pos[2] += t.lift_speed * dt
            self._set_pose(pos, orn)
            world.step()
            steps += 1
            if k == checkpoint and t.early_abort:
                climb = (checkpoint + 1) * t.lift_speed * dt
                if all(world.pose(b)[0][2] - z0 < 0.4 * climb for b, z0 in start_z.items()):
                    aborted = True
                    break
        if not aborted:
            world.step(int(t.hold_time / dt))
            steps += int(t.hold_time / dt)

        rise = {o.body: float(world.pose(o.body)[0][2] - o.settled_position[2]) for o in world.objects}
        lifted = sorted(b for b, r in rise.items() if r > t.success_rise)
        held = sorted(self._touching(0) & self._touching(1) & set(rise))
        outcome = GraspOutcome(False, "not_lifted", lifted, held, rise, opening, contact_stop, steps, gripped)
        if target is None:
            ok = [b for b in lifted if b in held]
            outcome.success = len(lifted) == 1 and len(ok) == 1
            outcome.reason = "lifted" if outcome.success else ("wrong_object" if len(lifted) > 1 else
                                                               "not_lifted")
        elif target in lifted and target in held and len(lifted) == 1:
            outcome.success, outcome.reason = True, "lifted"
        elif any(b != target for b in lifted):
            outcome.reason = "wrong_object"
        elif target in lifted:
            outcome.reason = "dropped"  # rose but no longer between both fingers
        self.park()
        return outcome


# ------------------------------------------------------------------------------------------------
# Pixels <-> world
# ------------------------------------------------------------------------------------------------
def surface_point(pixel: np.ndarray, depth: np.ndarray, camera: Camera) -> np.ndarray:
    """World point seen at a pixel (x, y), using the median valid depth of its 3x3 neighbourhood."""
    h, w = depth.shape
    if not (0 <= pixel[0] < w and 0 <= pixel[1] < h):
        raise ValueError(f"grasp centre (x={pixel[0]:.1f}, y={pixel[1]:.1f}) is outside the {w}x{h} image")
    col = int(np.clip(math.floor(pixel[0]), 0, w - 1))
    row = int(np.clip(math.floor(pixel[1]), 0, h - 1))
    patch = depth[max(row - 1, 0): row + 2, max(col - 1, 0): col + 2]
    valid = patch[np.isfinite(patch)]
    if not len(valid):
        raise ValueError(f"no valid depth around pixel (x={pixel[0]:.1f}, y={pixel[1]:.1f})")
    return camera.backproject(np.asarray(pixel, dtype=np.float64)[None], float(np.median(valid)))[0]


def world_grasp_from_pixels(grasps: Grasps, depth: np.ndarray, camera: Camera,
                            heightmap: HeightMap | None = None) -> list[WorldGrasp]:
    """World grasps for image-pixel grasps (one per row)."""
    out = []
    for center, axis, width in zip(grasps.center, grasps.axis, grasps.width):
        p = surface_point(center, depth, camera)
        ends = camera.intersect_plane(np.stack([center - axis * width / 2, center + axis * width / 2]),
                                      p[2])
        d = ends[1] - ends[0]
        surface_z = float(p[2])
        if heightmap is not None:
            # The highest surface within 5 mm of the centre: a single noisy depth pixel must not send
            # the fingertips 4.5 cm below a hole's edge.
            surface_z = max(surface_z, heightmap.max_in_rectangle(p[:2], 0.0, 0.01, 0.01))
        out.append(WorldGrasp(float(p[0]), float(p[1]), surface_z, math.atan2(d[1], d[0]),
                              float(np.linalg.norm(d[:2]))))
    return out


