"""The Bullet world: physics settings, a table, objects, a pinhole camera and rendering.

Conventions:

* World frame: z up, the table top is the plane z = 0, metres.
* Camera frame (:class:`Camera`): OpenCV style, x right, y down, z forward along the optical axis.
  ``pose`` is the 4x4 camera-to-world transform; ``intrinsics`` the 3x3 matrix K, for pixel
  coordinates with the origin at the top-left pixel's corner (pixel ``(row, col)`` has its centre at
  ``(x, y) = (col + 0.5, row + 0.5)``), the package's prompt convention.
* Depth is the distance along the optical axis (z in the camera frame), float32 metres: what the
  Jacquard ``perfect_depth.tiff`` files hold.
* Segmentation: an (H, W) int array of Bullet body ids, -1 where no object (the table is also -1).

Every random choice (camera, light, table colour) is drawn from a ``np.random.Generator`` passed in.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from graspsam.sim.camera import Camera
from graspsam.sim.objects import ObjectSpec, pybullet_data_dir
from graspsam.utils.cache import cache_root


def _pybullet() -> Any:
    try:
        import pybullet
    except ImportError as exc:  # pragma: no cover - optional extra
        raise ImportError("graspsam.sim needs pybullet: pip install 'graspsam[sim]'") from exc
    return pybullet


@dataclass
class PhysicsConfig:
    """Solver settings. The defaults are the measured ones (sim_feasibility notes): with fewer
    iterations or a larger step, heavy objects slip out of the fingers."""

    time_step: float = 1.0 / 240.0
    solver_iterations: int = 150
    gravity: float = -9.81
    # random_urdfs ship friction 1.0 but some everyday models 0.5, which makes grasps fail for reasons
    # unrelated to the grasp; objects are raised to this floor.
    min_object_friction: float = 1.0
    spinning_friction: float = 0.002


# ------------------------------------------------------------------------------------------------
# Lighting and table appearance
# ------------------------------------------------------------------------------------------------
@dataclass
class Lighting:
    direction: tuple[float, float, float] = (0.3, 0.2, 1.0)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    distance: float = 2.0
    ambient: float = 0.6
    diffuse: float = 0.5
    specular: float = 0.2
    shadow: bool = True

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def sample_lighting(rng: np.random.Generator) -> Lighting:
    az = rng.uniform(0, 2 * math.pi)
    el = math.radians(rng.uniform(35, 85))
    direction = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
    warm = rng.uniform(-0.1, 0.1)
    color = tuple(float(c) for c in np.clip([1.0 + warm, 1.0, 1.0 - warm], 0, 1))
    return Lighting(
        direction=tuple(float(v) for v in direction),
        color=color,  # type: ignore[arg-type]
        ambient=float(rng.uniform(0.4, 0.75)),
        diffuse=float(rng.uniform(0.3, 0.7)),
        specular=float(rng.uniform(0.0, 0.4)),
        shadow=bool(rng.random() < 0.7),
    )


@dataclass
class TableAppearance:
    rgba: tuple[float, float, float, float] = (0.75, 0.72, 0.68, 1.0)
    texture: str = "none"  # "none" | "noise" | "stripes" | "checker"
    texture_seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {"rgba": list(self.rgba), "texture": self.texture, "texture_seed": self.texture_seed}


def sample_table(rng: np.random.Generator) -> TableAppearance:
    rgb = rng.uniform(0.25, 0.95, 3)
    texture = str(rng.choice(["none", "noise", "stripes", "checker"]))
    return TableAppearance((*map(float, rgb), 1.0), texture,  # type: ignore[arg-type]
                           int(rng.integers(0, TEXTURE_VARIANTS)))


# Texture patterns per kind. Few enough that the cached PNGs stay a small, shared, fixed set.
TEXTURE_VARIANTS = 64
TEXTURE_VERSION = 1  # bump when _texture_image draws other patterns


def texture_cache_dir() -> Path:
    """Where table textures are cached (``$GRASPSAM_CACHE/sim_textures``, default ~/.cache/graspsam)."""
    return cache_root() / "sim_textures"


def _texture_image(kind: str, seed: int, size: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if kind == "noise":
        img = rng.uniform(0.75, 1.0, (size, size, 1)).repeat(3, 2)
    elif kind == "stripes":
        period = rng.integers(4, 16)
        y = np.arange(size)[:, None, None]
        img = np.broadcast_to(0.8 + 0.2 * ((y // period) % 2), (size, size, 3)).astype(np.float64)
        img = img * rng.uniform(0.92, 1.0, (size, size, 1))
    elif kind == "wood":  # grain along x: a render-time texture (sim.appearance), never drawn at annotation
        yy, xx = np.mgrid[:size, :size] / size
        wobble = 0.15 * np.sin(2 * np.pi * rng.uniform(1, 3) * xx)
        rings = np.sin(2 * np.pi * (rng.integers(3, 9) * yy + wobble))
        img = (0.8 + 0.12 * rings + rng.uniform(-0.04, 0.04, (size, size)))[..., None].repeat(3, 2)
    elif kind == "speckle":
        img = np.where(rng.random((size, size, 1)) < 0.08, rng.uniform(0.5, 0.8, (size, size, 1)), 1.0)
        img = img.repeat(3, 2)
    else:  # checker
        period = rng.integers(4, 16)
        yy, xx = np.mgrid[:size, :size]
        img = (0.75 + 0.25 * (((yy // period) + (xx // period)) % 2))[..., None].repeat(3, 2)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------------
# Rendering result
# ------------------------------------------------------------------------------------------------
@dataclass
class Rendering:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres along the optical axis
    segmentation: np.ndarray  # (H, W) int32 body ids, -1 = no object
    camera: Camera

    def mask(self, body: int) -> np.ndarray:
        return self.segmentation == body


# ------------------------------------------------------------------------------------------------
# Height map (for grasp pre-checks and the grasp height)
# ------------------------------------------------------------------------------------------------
@dataclass
class HeightMap:
    """Highest visible surface (world z) on a regular xy grid, built from a depth image.

    Cells never seen are ``-inf`` in ``z`` (treated as free space below the table) - with a camera above
    the table only thin slivers beside tall objects are unseen.
    """

    origin: np.ndarray  # (2,) world xy of cell (0, 0)'s corner
    resolution: float  # metres per cell
    z: np.ndarray  # (ny, nx) float
    owner: np.ndarray  # (ny, nx) int body id of the highest point, -1 table/none

    @classmethod
    def from_rendering(cls, rendering: Rendering, resolution: float = 0.002) -> HeightMap:
        pts = rendering.camera.point_cloud(rendering.depth).reshape(-1, 3)
        seg = rendering.segmentation.reshape(-1)
        ok = np.isfinite(pts).all(1)
        pts, seg = pts[ok], seg[ok]
        lo = pts[:, :2].min(0) - resolution
        hi = pts[:, :2].max(0) + resolution
        shape = np.ceil((hi - lo) / resolution).astype(int)[::-1]
        z = np.full(shape, -np.inf)
        owner = np.full(shape, -1, dtype=np.int64)
        ij = np.floor((pts[:, :2] - lo) / resolution).astype(int)
        flat = ij[:, 1] * shape[1] + ij[:, 0]
        order = np.argsort(pts[:, 2], kind="stable")  # later writes win: the highest point per cell
        zf, of = z.reshape(-1), owner.reshape(-1)
        zf[flat[order]] = pts[order, 2]
        of[flat[order]] = seg[order]
        return cls(lo, resolution, z, owner)

    def sample(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(z, owner) at world points (N, 2); outside the grid z = -inf (nothing there)."""
        ij = np.floor((np.asarray(xy).reshape(-1, 2) - self.origin) / self.resolution).astype(int)
        ny, nx = self.z.shape
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
        z = np.full(len(ij), -np.inf)
        owner = np.full(len(ij), -1, dtype=np.int64)
        z[inside] = self.z[ij[inside, 1], ij[inside, 0]]
        owner[inside] = self.owner[ij[inside, 1], ij[inside, 0]]
        return z, owner

    def max_in_rectangle(self, center: np.ndarray, yaw: float, length: float, width: float,
                         exclude: int | None = None) -> float:
        """Highest z inside a rotated rectangle (``length`` along ``yaw``), optionally ignoring a body."""
        step = self.resolution * 0.7
        u = np.arange(-length / 2, length / 2 + 1e-9, step)
        v = np.arange(-width / 2, width / 2 + 1e-9, step)
        uu, vv = np.meshgrid(u, v)
        c, s = math.cos(yaw), math.sin(yaw)
        xy = np.stack([center[0] + c * uu - s * vv, center[1] + s * uu + c * vv], -1).reshape(-1, 2)
        z, owner = self.sample(xy)
        if exclude is not None:
            z = z[owner != exclude]
        return float(z.max()) if len(z) else -math.inf


# ------------------------------------------------------------------------------------------------
# The world
# ------------------------------------------------------------------------------------------------
@dataclass
class PlacedObject:
    spec: ObjectSpec
    body: int
    settled_position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    settled_orientation: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))


def _mesh_centre(path: Path) -> np.ndarray:
    """Centre of the bounding box of an OBJ file's vertices."""
    verts = []
    with open(path, errors="replace") as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append([float(v) for v in line.split()[1:4]])
    if not verts:
        raise ValueError(f"{path}: no vertices ('v x y z' lines) in this OBJ file")
    v = np.asarray(verts)
    return (v.min(0) + v.max(0)) / 2


class _Client:
    """Bullet calls bound to one physics server (what ``pybullet_utils.BulletClient`` does, without the
    stray ``argv[0]=`` it prints to stdout, which would corrupt ``--json -`` output)."""

    def __init__(self, pb: Any) -> None:
        self._pb = pb
        self._id = pb.connect(pb.DIRECT)
        if self._id < 0:
            raise RuntimeError("could not start a Bullet physics server (p.DIRECT)")

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._pb, name)
        if callable(attr):
            return functools.partial(attr, physicsClientId=self._id)
        return attr


class World:
    """One Bullet physics client (``p.DIRECT``: headless, TinyRenderer) with a table and objects."""

    def __init__(self, physics: PhysicsConfig | None = None) -> None:
        pb = _pybullet()
        self.pb = pb
        self.physics = physics or PhysicsConfig()
        self.client = _Client(pb)
        self.objects: list[PlacedObject] = []
        self.table: int = -1
        self.reset()

    # --- lifecycle -------------------------------------------------------------------------------
    def reset(self, table: TableAppearance | None = None) -> None:
        """Empty the world: a fresh simulation with only the table (deterministic from here on)."""
        c = self.client
        c.resetSimulation()
        c.setGravity(0, 0, self.physics.gravity)
        c.setPhysicsEngineParameter(fixedTimeStep=self.physics.time_step,
                                    numSolverIterations=self.physics.solver_iterations,
                                    deterministicOverlappingPairs=1)
        self.table = c.loadURDF(str(pybullet_data_dir() / "plane.urdf"), [0, 0, 0], useFixedBase=True)
        c.changeDynamics(self.table, -1, lateralFriction=1.0)
        self.objects = []
        self.set_table_appearance(table or TableAppearance())

    def close(self) -> None:
        try:
            self.client.disconnect()
        except Exception:  # already disconnected (e.g. at interpreter shutdown)
            pass

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def set_table_appearance(self, table: TableAppearance) -> None:
        c = self.client
        kwargs: dict[str, Any] = {"rgbaColor": list(table.rgba)}
        if table.texture != "none":
            # The version names the pattern generator (_texture_image): a cache written by another
            # generator would change the pixels of a scene rendered from its manifest.
            path = texture_cache_dir() / f"v{TEXTURE_VERSION}_{table.texture}_{table.texture_seed}.png"
            if not path.exists():
                import io

                from PIL import Image

                buf = io.BytesIO()
                Image.fromarray(_texture_image(table.texture, table.texture_seed)).save(buf, format="PNG")
                path.parent.mkdir(parents=True, exist_ok=True)
                # Written under a unique name and renamed: parallel workers may create it at once.
                tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
                tmp.write_bytes(buf.getvalue())
                tmp.replace(path)
            kwargs["textureUniqueId"] = c.loadTexture(str(path))
        else:
            kwargs["textureUniqueId"] = -1
        c.changeVisualShape(self.table, -1, **kwargs)

    # --- objects ---------------------------------------------------------------------------------
    def add_object(self, spec: ObjectSpec, position: np.ndarray, orientation: np.ndarray) -> int:
        """Load an object; returns its body id."""
        c = self.client
        pos, orn = list(map(float, position)), list(map(float, orientation))
        if spec.kind == "urdf":
            try:
                body = c.loadURDF(str(spec.path), pos, orn, globalScaling=spec.scale)
            except Exception as exc:
                raise ValueError(f"Bullet could not load object {spec.name!r} from {spec.path}: {exc}") \
                    from exc
        else:
            scale = [spec.scale] * 3
            # Bullet puts the centre of mass at the mesh origin; some models sit far from theirs and
            # would pivot about an empty point, so the mesh is shifted to centre its bounding box.
            offset = (-_mesh_centre(spec.path) * spec.scale).tolist()
            col = c.createCollisionShape(self.pb.GEOM_MESH, fileName=str(spec.path), meshScale=scale,
                                         collisionFramePosition=offset)
            vis = c.createVisualShape(self.pb.GEOM_MESH, fileName=str(spec.path), meshScale=scale,
                                      visualFramePosition=offset)
            if col < 0 or vis < 0:
                raise ValueError(f"Bullet could not load mesh {spec.path} for object {spec.name!r}")
            body = c.createMultiBody(spec.mass, col, vis, pos, orn)
        friction = max(c.getDynamicsInfo(body, -1)[1], self.physics.min_object_friction)
        c.changeDynamics(body, -1, lateralFriction=friction, spinningFriction=self.physics.spinning_friction)
        if spec.rgba is not None:
            c.changeVisualShape(body, -1, rgbaColor=list(spec.rgba))
        self.objects.append(PlacedObject(spec, body))
        return body

    def remove_object(self, body: int) -> None:
        self.client.removeBody(body)
        self.objects = [o for o in self.objects if o.body != body]

    def aabb(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.client.getAABB(body)
        return np.array(lo), np.array(hi)

    def pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        pos, orn = self.client.getBasePositionAndOrientation(body)
        return np.array(pos), np.array(orn)

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.client.stepSimulation()

    def settle(self, max_steps: int = 1200, min_steps: int = 60, tol: float = 2e-3) -> int:
        """Step until every object is (nearly) at rest; returns the steps taken."""
        steps = 0
        while steps < max_steps:
            self.step(20)
            steps += 20
            if steps >= min_steps and all(self._speed(o.body) < tol for o in self.objects):
                break
        for o in self.objects:
            o.settled_position, o.settled_orientation = self.pose(o.body)
        return steps

    def _speed(self, body: int) -> float:
        lin, ang = self.client.getBaseVelocity(body)
        return float(np.linalg.norm(lin) + 0.05 * np.linalg.norm(ang))

    def restore_settled(self) -> None:
        """Put every object back at its settled pose, at rest (before each grasp trial)."""
        for o in self.objects:
            self.client.resetBasePositionAndOrientation(o.body, o.settled_position.tolist(),
                                                        o.settled_orientation.tolist())
            self.client.resetBaseVelocity(o.body, [0, 0, 0], [0, 0, 0])

    # --- rendering -------------------------------------------------------------------------------
    def render(self, camera: Camera, lighting: Lighting | None = None) -> Rendering:
        light = lighting or Lighting()
        w, h = camera.width, camera.height
        _, _, rgba, zbuf, seg = self.client.getCameraImage(
            w, h,
            viewMatrix=camera.view_matrix(),
            projectionMatrix=camera.projection_matrix(),
            lightDirection=list(light.direction),
            lightColor=list(light.color),
            lightDistance=light.distance,
            shadow=int(light.shadow),
            lightAmbientCoeff=light.ambient,
            lightDiffuseCoeff=light.diffuse,
            lightSpecularCoeff=light.specular,
            renderer=self.pb.ER_TINY_RENDERER,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3].copy()
        zbuf = np.asarray(zbuf, dtype=np.float64).reshape(h, w)
        n, f = camera.near, camera.far
        depth = (f * n / (f - (f - n) * zbuf)).astype(np.float32)
        depth[zbuf >= 1.0] = np.nan  # nothing rendered there (beyond the far plane)
        seg = np.asarray(seg, dtype=np.int64).reshape(h, w)
        body = np.where(seg < 0, -1, seg & 0xFFFFFF)  # the high bits carry the link index
        body[body == self.table] = -1
        return Rendering(rgb, depth, body.astype(np.int32), camera)
