"""Scenes: objects dropped on a table, settled, and rendered from a randomised camera.

* ``single``: one object near the table centre (Jacquard-like).
* ``clutter``: 1-6 objects dropped one after another into a 16 cm square (Grasp-Anything-like and the
  paper's robot experiment), so they touch and overlap.

A scene is a pure function of ``(objects, config, seed)``: the same seed gives the same scene, bit for
bit, whichever process builds it (Bullet is deterministic for the same sequence of calls in a fresh
simulation, and every random draw comes from the seeded generator).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from graspsam.sim.camera import CameraRandomization, sample_camera, top_down_camera
from graspsam.sim.objects import ObjectSpec
from graspsam.sim.world import (
    HeightMap,
    Lighting,
    Rendering,
    TableAppearance,
    World,
    sample_lighting,
    sample_table,
)

KINDS = ("single", "clutter")
DEFAULT_IMAGE_SIZE = {"single": 1024, "clutter": 416}  # Jacquard and Grasp-Anything resolutions
# Camera distance ranges (metres, 45° field of view): a single object fills about a quarter of the
# image width (field 0.37-0.41 m), a 6-object pile about half (field 0.46-0.58 m).
CAMERA_DISTANCE = {"single": (0.45, 0.50), "clutter": (0.55, 0.70)}

# Named colours for the untextured random_urdfs blobs: the colour word makes a usable text prompt
# ("red object") where the blobs have no category name.
PALETTE: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.1, 0.1),
    "green": (0.1, 0.7, 0.2),
    "blue": (0.1, 0.25, 0.9),
    "yellow": (0.95, 0.85, 0.1),
    "orange": (1.0, 0.5, 0.05),
    "purple": (0.55, 0.15, 0.75),
    "pink": (1.0, 0.5, 0.7),
    "white": (0.95, 0.95, 0.95),
    "black": (0.08, 0.08, 0.08),
    "brown": (0.5, 0.3, 0.12),
    "cyan": (0.1, 0.8, 0.85),
    "gray": (0.5, 0.5, 0.5),
}


@dataclass
class SceneConfig:
    kind: str = "single"
    image_size: int | None = None  # None: 1024 for single, 416 for clutter
    min_objects: int = 1
    max_objects: int = 6
    clutter_area: float = 0.16  # side of the square objects are dropped into (metres)
    single_jitter: float = 0.03  # single objects land within this of the centre
    randomize_appearance: bool = True  # camera, lights, table and blob colours; off = a fixed top view
    camera: CameraRandomization | None = None  # None: the kind's default (CAMERA_DISTANCE)
    min_visible_fraction: float = 0.15  # of an object's unoccluded size; less and it is dropped
    min_pixels: int = 30

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"scene kind must be one of {KINDS}, got {self.kind!r}")
        if not 1 <= self.min_objects <= self.max_objects:
            raise ValueError(f"need 1 <= min_objects <= max_objects, got {self.min_objects}, "
                             f"{self.max_objects}")
        if self.image_size is not None and not 32 <= self.image_size <= 4096:
            raise ValueError(f"image_size must be in [32, 4096], got {self.image_size}")

    @property
    def size(self) -> int:
        return self.image_size or DEFAULT_IMAGE_SIZE[self.kind]

    @property
    def camera_randomization(self) -> CameraRandomization:
        return self.camera or CameraRandomization(distance=CAMERA_DISTANCE[self.kind])


@dataclass
class SceneObject:
    spec: ObjectSpec
    body: int
    text: str  # prompt phrase, e.g. "red object", "duck"
    position: np.ndarray
    orientation: np.ndarray
    rgba: tuple[float, float, float, float] | None = None  # colour the scene gave it (None: its own)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def split(self) -> str:
        return self.spec.split

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.spec.name, "text": self.text, "split": self.spec.split, "source": self.spec.source,
            "position": self.position.tolist(), "orientation_xyzw": self.orientation.tolist(),
        }


@dataclass
class Scene:
    kind: str
    seed: int
    objects: list[SceneObject]
    rendering: Rendering
    lighting: Lighting
    table: TableAppearance
    _heightmap: HeightMap | None = None

    @property
    def rgb(self) -> np.ndarray:
        return self.rendering.rgb

    @property
    def depth(self) -> np.ndarray:
        return self.rendering.depth

    @property
    def camera(self):
        return self.rendering.camera

    def mask(self, index: int) -> np.ndarray:
        return self.rendering.segmentation == self.objects[index].body

    @property
    def heightmap(self) -> HeightMap:
        if self._heightmap is None:
            self._heightmap = HeightMap.from_rendering(self.rendering)
        return self._heightmap

    def description(self) -> str:
        texts = [o.text for o in self.objects]
        if len(texts) == 1:
            return f"a {texts[0]} on a table"
        return "a table with " + ", ".join(f"a {t}" for t in texts[:-1]) + f" and a {texts[-1]}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind, "seed": self.seed, "objects": [o.to_dict() for o in self.objects],
            "camera": self.camera.to_dict(), "lighting": self.lighting.to_dict(),
            "table": self.table.to_dict(), "description": self.description(),
        }


def draw_objects(pool: list[ObjectSpec], config: SceneConfig, rng: np.random.Generator) -> list[ObjectSpec]:
    """Objects for a clutter scene: a random count in [min_objects, max_objects], without repeats."""
    if not pool:
        raise ValueError("empty object pool")
    hi = min(config.max_objects, len(pool))
    k = int(rng.integers(min(config.min_objects, hi), hi + 1))
    return [pool[i] for i in rng.choice(len(pool), size=k, replace=False)]


def _random_quaternion(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def build_scene(
    world: World,
    objects: list[ObjectSpec],
    config: SceneConfig,
    seed: int | np.random.SeedSequence,
    max_retries: int = 4,
) -> Scene:
    """Reset ``world``, drop ``objects``, settle, render. Objects that end up invisible (off the image,
    hidden under others) are removed; if none is left the drop is retried with new poses."""
    if not objects:
        raise ValueError("a scene needs at least one object")
    rng = np.random.default_rng(seed)
    seed_int = seed if isinstance(seed, int) else int(seed.generate_state(1)[0])
    size = config.size
    for _attempt in range(max_retries + 1):
        if config.randomize_appearance:
            table = sample_table(rng)
            lighting = sample_lighting(rng)
            camera = sample_camera(rng, size, randomization=config.camera_randomization)
        else:
            table, lighting = TableAppearance(), Lighting()
            cr = config.camera_randomization
            camera = top_down_camera(size, distance=float(np.mean(cr.distance)), fov_deg=cr.fov_deg)
        world.reset(table)
        placed: list[tuple[ObjectSpec, int, str]] = []
        colours: dict[int, tuple[float, float, float, float]] = {}
        for spec in objects:
            text = spec.text
            body = world.add_object(spec, [0, 0, 1.0], _random_quaternion(rng))
            # Both procedural sets are grey or one colour: a palette colour names the object.
            if spec.source in ("random_urdfs", "tools") and config.randomize_appearance:
                colour = str(rng.choice(list(PALETTE)))
                colours[body] = (*PALETTE[colour], 1.0)
                world.client.changeVisualShape(body, -1, rgbaColor=list(colours[body]))
                text = f"{colour} {spec.text}"
            elif spec.source in ("random_urdfs", "tools"):
                text = f"{_nearest_colour(world, body)} {spec.text}"
            lo, hi = world.aabb(body)
            if config.kind == "single":
                xy = np.zeros(2)
                drop = 0.01
            else:
                xy = rng.uniform(-0.5, 0.5, 2) * config.clutter_area
                tops = [world.aabb(b)[1][2] for _, b, _ in placed] or [0.0]
                drop = max(tops) + 0.01
            pos, orn = world.pose(body)
            new_pos = [xy[0] + pos[0] - (lo[0] + hi[0]) / 2, xy[1] + pos[1] - (lo[1] + hi[1]) / 2,
                       pos[2] - lo[2] + drop]
            world.client.resetBasePositionAndOrientation(body, new_pos, orn.tolist())
            placed.append((spec, body, text))
            world.step(60)  # let it land before the next one falls on it
        world.settle()
        # Objects roll when they topple over; the table is uniform, so sliding the whole settled pile
        # back to where it was aimed changes nothing physical and keeps it in the camera's view.
        aim = (rng.uniform(-1, 1, 2) * config.single_jitter if config.kind == "single"
               else rng.uniform(-1, 1, 2) * 0.02)
        _recentre(world, aim)
        rendering = world.render(camera, lighting)
        kept = _visible_objects(world, rendering, placed, config)
        if kept:
            for _, body, _ in placed:
                if body not in {b for _, b, _ in kept}:
                    world.remove_object(body)
            if len(kept) < len(placed):
                world.settle(max_steps=240)
                rendering = world.render(camera, lighting)
            scene_objects = [SceneObject(spec, body, text, *world.pose(body), rgba=colours.get(body))
                             for spec, body, text in kept]
            return Scene(config.kind, seed_int, scene_objects, rendering, lighting, table)
    raise RuntimeError(f"could not build a scene with visible objects from {[o.name for o in objects]} "
                       f"after {max_retries + 1} attempts")


def _recentre(world: World, aim: np.ndarray) -> None:
    centres = [np.mean(world.aabb(o.body), axis=0)[:2] for o in world.objects]
    shift = np.asarray(aim) - np.mean(centres, axis=0)
    for o in world.objects:
        pos, orn = world.pose(o.body)
        world.client.resetBasePositionAndOrientation(o.body, [pos[0] + shift[0], pos[1] + shift[1], pos[2]],
                                                     orn.tolist())
        world.client.resetBaseVelocity(o.body, [0, 0, 0], [0, 0, 0])
    world.settle(max_steps=120, min_steps=20)


def _nearest_colour(world: World, body: int) -> str:
    rgba = world.client.getVisualShapeData(body)[0][7]
    return min(PALETTE, key=lambda k: sum((a - b) ** 2 for a, b in zip(PALETTE[k], rgba[:3])))


def _visible_objects(world: World, rendering: Rendering, placed: list[tuple[ObjectSpec, int, str]],
                     config: SceneConfig) -> list[tuple[ObjectSpec, int, str]]:
    """Objects resting on the table area, inside the image, and visible enough to be prompted."""
    cam = rendering.camera
    f = cam.intrinsics[0, 0]
    kept = []
    for spec, body, text in placed:
        lo, hi = world.aabb(body)
        # Fell through the table or balanced on something absurd. (Not lo[2] < 0: the AABB of some
        # random_urdfs meshes reaches below the table while the object rests on it.)
        if world.pose(body)[0][2] < -0.01 or hi[2] > 0.5:
            continue
        pixels = int((rendering.segmentation == body).sum())
        # Expected unoccluded footprint in pixels at this distance: the drop criterion does not depend
        # on the image resolution.
        dist = max(float(np.linalg.norm(cam.position - (lo + hi) / 2)), 0.1)
        footprint = (hi[0] - lo[0]) * (hi[1] - lo[1]) * (f / dist) ** 2 * math.pi / 4
        if pixels >= config.min_pixels and pixels >= config.min_visible_fraction * footprint:
            kept.append((spec, body, text))
    return kept
