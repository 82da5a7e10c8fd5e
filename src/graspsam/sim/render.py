"""Draw a dataset from a scene manifest: the settled scene rebuilt without physics, rendered, written.

A scene record (:mod:`graspsam.sim.manifest`) holds every object's settled pose and colour, the camera,
the light and the table, and every candidate grasp with its trial's outcome. :func:`rebuild_scene`
loads the objects straight at their settled poses (no stepping: nothing moves) and renders; with the
recorded camera, light and colours the pictures are those the annotation saw, pixel for pixel, so the
recorded rectangles stay exact. :func:`render_dataset` writes every scene in the Jacquard or
Grasp-Anything layout that the dataset loaders read.

Appearance randomisation (:class:`~graspsam.sim.appearance.AppearanceConfig`) changes only how the
scene looks (colours, textures, light, camera placement within the annotated limits, sensor effects),
never where anything is, so the physics labels stay valid. With every randomisation off the files are
the plain ones ``graspsam sim generate`` writes.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from graspsam.sim.annotate import ObjectAnnotation
from graspsam.sim.appearance import apply_sensor, sample_look
from graspsam.sim.camera import Camera
from graspsam.sim.gripper import world_grasp_from_pixels
from graspsam.sim.manifest import SKIPPED_PREFIX, SUCCESS, Manifest, read_manifest
from graspsam.sim.objects import ObjectSpec, object_set
from graspsam.sim.scenes import Scene, SceneObject
from graspsam.sim.world import Lighting, TableAppearance, World
from graspsam.sim.writers import GraspAnythingWriter, JacquardWriter, write_split_files
from graspsam.structures.grasps import Grasps


# ------------------------------------------------------------------------------------------------
# Scene <-> record
# ------------------------------------------------------------------------------------------------
def camera_record(camera: Camera) -> dict[str, Any]:
    return {"width": camera.width, "height": camera.height, "fov_deg": camera.fov_deg,
            "near": camera.near, "far": camera.far, "pose": camera.pose.tolist()}


def camera_from_record(record: dict[str, Any]) -> Camera:
    return Camera(int(record["width"]), int(record["height"]), float(record["fov_deg"]),
                  np.asarray(record["pose"], dtype=np.float64), float(record["near"]), float(record["far"]))


def lighting_from_record(record: dict[str, Any]) -> Lighting:
    return Lighting(direction=tuple(record["direction"]), color=tuple(record["color"]),  # type: ignore[arg-type]
                    distance=float(record["distance"]), ambient=float(record["ambient"]),
                    diffuse=float(record["diffuse"]), specular=float(record["specular"]),
                    shadow=bool(record["shadow"]))


def table_from_record(record: dict[str, Any]) -> TableAppearance:
    return TableAppearance(tuple(record["rgba"]), str(record["texture"]),  # type: ignore[arg-type]
                           int(record["texture_seed"]))


def _grasp_rows(grasps: Grasps) -> list[list[float]]:
    return np.stack([grasps.center[:, 0], grasps.center[:, 1], grasps.angle, grasps.width, grasps.jaw],
                    axis=1).tolist() if len(grasps) else []


def _outcome_label(entry: dict[str, Any]) -> str:
    if "skipped" in entry:
        return SKIPPED_PREFIX + str(entry["skipped"])
    return str(entry["reason"])


def scene_record(scene: Scene, annotations: list[ObjectAnnotation], index: int, view: int) -> dict[str, Any]:
    """The manifest record of an annotated scene (what :func:`rebuild_scene` needs, and the trials)."""

    grasps = []
    for ann in annotations:
        cands = ann.candidates if ann.candidates is not None else Grasps.empty()
        labels = ["untried"] * len(cands)
        for entry in ann.outcomes:
            labels[int(entry["candidate"])] = _outcome_label(entry)
        # The world anchor of each rectangle: the surface point under its centre and the closing axis
        # in the plane of that point (rounded to 10 µm / 10 µrad: far below a pixel).
        anchors = [[round(v, 5) for v in (g.x, g.y, g.surface_z, g.yaw, g.opening)]
                   for g in world_grasp_from_pixels(cands, scene.depth, scene.camera)] if len(cands) else []
        grasps.append({"candidates": _grasp_rows(cands), "anchors": anchors, "outcomes": labels})
    return {
        "index": int(index), "view": int(view), "scene_seed": int(scene.seed),
        "objects": [{"name": o.name, "split": o.split, "source": o.spec.source, "text": o.text,
                     "rgba": list(o.rgba) if o.rgba is not None else None,
                     "position": o.position.tolist(), "orientation_xyzw": o.orientation.tolist()}
                    for o in scene.objects],
        "camera": camera_record(scene.camera), "lighting": scene.lighting.to_dict(),
        "table": scene.table.to_dict(), "grasps": grasps,
    }


# Labels that make a candidate neither positive nor negative: never tried (an annotation that stopped
# early), or hidden from a moved camera (render time only, never in a manifest).
UNLABELLED = ("untried", "hidden")


def _annotation(cands: Grasps, labels: list[str]) -> ObjectAnnotation:
    """Positives (``lifted``) and negatives (failed trials) of candidates with their outcome labels."""
    pos = [k for k, o in enumerate(labels) if o == SUCCESS]
    neg = [k for k, o in enumerate(labels)
           if o != SUCCESS and o not in UNLABELLED and not o.startswith(SKIPPED_PREFIX)]
    skipped = sum(1 for o in labels if o.startswith(SKIPPED_PREFIX))
    outcomes = [({"candidate": k, "skipped": o[len(SKIPPED_PREFIX):]} if o.startswith(SKIPPED_PREFIX)
                 else {"candidate": k, "success": o == SUCCESS, "reason": o})
                for k, o in enumerate(labels) if o not in UNLABELLED]
    return ObjectAnnotation(cands[pos] if pos else Grasps.empty(), cands[neg] if neg else Grasps.empty(),
                            len(pos) + len(neg), skipped, outcomes, cands)


def annotations_from_record(record: dict[str, Any]) -> list[ObjectAnnotation]:
    """Each object's annotation as the trials gave it, in the recorded camera's pixels."""
    out = []
    for grasps in record["grasps"]:
        rows = np.asarray(grasps["candidates"], dtype=np.float64).reshape(-1, 5)
        cands = Grasps(rows[:, :2], rows[:, 2], rows[:, 3], rows[:, 4], np.ones(len(rows)))
        out.append(_annotation(cands, grasps["outcomes"]))
    return out


def object_lookup(objects: str) -> dict[str, ObjectSpec]:
    """Object name -> spec for a generator's object set (both splits: a record names its objects)."""
    return {o.name: o for o in object_set(objects, "all")}


def rebuild_scene(world: World, record: dict[str, Any], kind: str, specs: dict[str, ObjectSpec],
                  camera: Camera | None = None, lighting: Lighting | None = None,
                  table: TableAppearance | None = None,
                  colours: list[tuple[float, float, float, float] | None] | None = None) -> Scene:
    """Reset ``world``, place the record's objects at their settled poses and render.

    ``camera``, ``lighting``, ``table`` and ``colours`` (one per object, None keeps the recorded one)
    replace the recorded appearance; positions never change.
    """
    table = table or table_from_record(record["table"])
    lighting = lighting or lighting_from_record(record["lighting"])
    camera = camera or camera_from_record(record["camera"])
    world.reset(table)
    objects = []
    for k, obj in enumerate(record["objects"]):
        spec = specs.get(obj["name"])
        if spec is None:
            raise ValueError(f"scene {record['index']}: object {obj['name']!r} is not in this object set")
        position = np.asarray(obj["position"], dtype=np.float64)
        orientation = np.asarray(obj["orientation_xyzw"], dtype=np.float64)
        body = world.add_object(spec, position, orientation)
        # The record holds Bullet's base pose, the centre-of-mass frame; loadURDF places the link frame
        # there, which differs for URDFs with an inertial offset (duck: 2 cm, teddy: 9 cm).
        world.client.resetBasePositionAndOrientation(body, position.tolist(), orientation.tolist())
        rgba = colours[k] if colours is not None and colours[k] is not None else obj["rgba"]
        if rgba is not None:
            world.client.changeVisualShape(body, -1, rgbaColor=list(rgba))
        objects.append(SceneObject(spec, body, str(obj["text"]), position, orientation,
                                   rgba=tuple(rgba) if rgba is not None else None))  # type: ignore[arg-type]
    rendering = world.render(camera, lighting)
    return Scene(kind, int(record["scene_seed"]), objects, rendering, lighting, table)


# ------------------------------------------------------------------------------------------------
# Grasps under another camera
# ------------------------------------------------------------------------------------------------
def reproject_grasps(grasps: Grasps, anchors: np.ndarray, old: Camera, new: Camera) -> Grasps:
    """The rectangles of ``grasps`` (pixels of camera ``old``) as seen by camera ``new``.

    Each rectangle's jaw ends are its world anchor's (surface point, closing axis, opening) projected
    into the new image, its centre their midpoint; the jaw (finger width) scales with the focal length
    over depth.
    Unchanged rectangles when ``new`` equals ``old`` up to the image size (a pure scaling).
    """
    if not len(grasps):
        return grasps
    a = np.asarray(anchors, dtype=np.float64).reshape(-1, 5)
    centre = a[:, :3]
    axis = np.stack([np.cos(a[:, 3]), np.sin(a[:, 3]), np.zeros(len(a))], axis=1) * (a[:, 4:5] / 2)
    ends = new.project(np.concatenate([centre - axis, centre + axis]))
    # The rectangle's centre is its jaws' midpoint in the image: under perspective that is not quite
    # where the anchor point projects (well under a pixel apart), and the jaws are what a grasp is.
    uv = (ends[len(a):] + ends[: len(a)]) / 2
    d = ends[len(a):] - ends[: len(a)]
    width = np.hypot(d[:, 0], d[:, 1])
    # Screen angles are counter-clockwise with y down: angle = atan2(-dy, dx).
    angle = np.arctan2(-d[:, 1], d[:, 0])

    def z_cam(camera: Camera) -> np.ndarray:
        return (np.linalg.inv(camera.pose) @ np.c_[centre, np.ones(len(centre))].T).T[:, 2]

    jaw = grasps.jaw * (new.intrinsics[0, 0] / z_cam(new)) / (old.intrinsics[0, 0] / z_cam(old))
    return Grasps(uv, angle, width, jaw, grasps.quality)


def scale_grasps(grasps: Grasps, factor: float) -> Grasps:
    """Rectangles of an image rendered ``factor`` times larger by the same camera (same field of view)."""
    if factor == 1.0 or not len(grasps):
        return grasps
    return Grasps(grasps.center * factor, grasps.angle, grasps.width * factor, grasps.jaw * factor,
                  grasps.quality)


def scaled_camera(camera: Camera, size: int) -> Camera:
    """The same camera drawing a ``size`` x ``size`` image (square images only, as the generator's)."""
    if camera.width != camera.height:
        raise ValueError("rendering at another size needs a square camera, "
                         f"got {camera.width}x{camera.height}")
    return Camera(size, size, camera.fov_deg, camera.pose, camera.near, camera.far)


def _transform_annotations(annotations: list[ObjectAnnotation], record: dict[str, Any], old: Camera,
                           new: Camera, factor: float, depth: np.ndarray | None = None
                           ) -> list[ObjectAnnotation]:
    """The annotations in the pixels of the camera that drew the images: ``new`` if it moved, else the
    recorded camera at ``factor`` times the size.

    Under a moved camera a rectangle whose centre left the image, or whose surface point is hidden
    behind something nearer (``depth``, the new render's), is neither positive nor negative."""
    out = []
    for ann, grasps in zip(annotations, record["grasps"]):
        cands = ann.candidates if ann.candidates is not None else Grasps.empty()
        labels = list(grasps["outcomes"])
        if new is not old:
            anchors = np.asarray(grasps["anchors"], dtype=np.float64).reshape(-1, 5)
            cands = reproject_grasps(cands, anchors, old, new)
            if depth is not None and len(cands):
                for k in np.flatnonzero(~_seen(cands.center, anchors[:, :3], new, depth)):
                    labels[k] = "hidden"
        else:
            cands = scale_grasps(cands, factor)
        out.append(_annotation(cands, labels))
    return out


def _seen(centres: np.ndarray, points: np.ndarray, camera: Camera, depth: np.ndarray,
          tolerance: float = 0.005) -> np.ndarray:
    """Whether each world point (drawn at pixel ``centres``) is inside the image and not behind a
    surface more than ``tolerance`` metres nearer in the rendered ``depth``."""
    h, w = depth.shape
    col, row = np.floor(centres[:, 0]).astype(int), np.floor(centres[:, 1]).astype(int)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    z = (np.linalg.inv(camera.pose) @ np.c_[points, np.ones(len(points))].T).T[:, 2]
    seen = inside.copy()
    d = depth[row[inside], col[inside]]
    seen[inside] = ~(np.isfinite(d) & (d < z[inside] - tolerance))
    return seen


# ------------------------------------------------------------------------------------------------
# Writing a dataset
# ------------------------------------------------------------------------------------------------
@dataclass
class RenderConfig:
    image_size: int | None = None  # None: the annotated size
    seed: int = 0  # seeds the appearance randomisation (not used when it is off)
    appearance: Any = None  # graspsam.sim.appearance.AppearanceConfig; None: the plain recorded look
    scenes: int | None = None  # render only scenes with index < this (a prefix of the manifest)
    workers: int = 1

    def __post_init__(self) -> None:
        if self.image_size is not None and not 32 <= self.image_size <= 4096:
            raise ValueError(f"image_size must be in [32, 4096], got {self.image_size}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.scenes is not None and self.scenes < 0:
            raise ValueError(f"scenes must be >= 0, got {self.scenes}")


def scene_sha(kind: str, seed: int, index: int) -> str:
    """The Grasp-Anything scene id: a sha256 like the real dataset's, stable for (kind, seed, index)."""
    import hashlib

    return hashlib.sha256(f"graspsam-sim:{kind}:{seed}:{index}".encode()).hexdigest()


class SceneRenderer:
    """Renders records of one manifest into one output folder (one Bullet world, reused)."""

    def __init__(self, out: str | Path, generator: dict[str, Any], config: RenderConfig,
                 world: World | None = None) -> None:

        self.out = Path(out)
        self.kind = str(generator["kind"])
        self.seed = int(generator["seed"])
        self.annotated_size = int(generator["image_size"])
        self.config = config
        self.specs = object_lookup(str(generator["objects"]))
        self.world = world or World()
        self._own_world = world is None
        self.writer = JacquardWriter(self.out) if self.kind == "single" else GraspAnythingWriter(self.out)

    def close(self) -> None:
        if self._own_world:
            self.world.close()

    def render(self, record: dict[str, Any]) -> list[dict[str, Any]]:
        """Rebuild, render and write one scene; returns its dataset samples (none if no object has a
        successful trial)."""
        if "error" in record:  # the physics could not build this scene: nothing to draw
            return []
        index = int(record["index"])
        size = self.config.image_size or self.annotated_size
        recorded = camera_from_record(record["camera"])
        base = scaled_camera(recorded, size) if size != recorded.width else recorded
        appearance = self.config.appearance
        look = None
        if appearance is not None and appearance.enabled:

            look = sample_look(appearance, record, base,
                               np.random.default_rng([self.config.seed, self.seed, index, 11]), self.kind)
        camera = look.camera if look is not None and look.camera is not None else base
        scene = rebuild_scene(self.world, record, self.kind, self.specs, camera=camera,
                              lighting=look.lighting if look is not None else None,
                              table=look.table if look is not None else None,
                              colours=look.colours if look is not None else None)
        annotations = annotations_from_record(record)
        moved = camera is not base
        annotations = _transform_annotations(annotations, record, recorded, camera if moved else recorded,
                                             size / recorded.width, depth=scene.depth if moved else None)
        if moved:
            annotations = [_visible_only(a, scene, k) for k, a in enumerate(annotations)]
        if look is not None:

            rng = np.random.default_rng([self.config.seed, self.seed, index, 12])
            scene.rendering.rgb = apply_sensor(scene.rendering.rgb, scene, look, rng)
        rng_files = np.random.default_rng([self.seed, index, 2])
        depth_model = look.depth if look is not None else None
        if self.kind == "single":
            return self.writer.write(scene, annotations, int(record.get("view", 0)), rng_files,
                                     depth_model=depth_model)
        return self.writer.write(scene, annotations, scene_sha(self.kind, self.seed, index), rng_files,
                                 depth_model=depth_model)


def _visible_only(ann: ObjectAnnotation, scene: Scene, k: int, min_pixels: int = 30) -> ObjectAnnotation:
    """Under a moved camera, no sample for an object it barely sees (the annotation camera saw every
    kept object, this one may not); ``min_pixels`` at 256 px, scaled with the image area."""
    h, w = scene.rendering.segmentation.shape
    if int(scene.mask(k).sum()) < min_pixels * h * w / 256**2:
        return ObjectAnnotation(Grasps.empty(), Grasps.empty(), ann.trials, ann.skipped, ann.outcomes,
                                ann.candidates)
    return ann


_WORKER: dict[str, Any] = {}


def _worker_init(out: str, generator: dict[str, Any], config: RenderConfig) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C (see sim.generate)
    _WORKER["renderer"] = SceneRenderer(out, generator, config)


def _worker_render(record: dict[str, Any]) -> tuple[int, list[dict[str, Any]]]:
    return int(record["index"]), _WORKER["renderer"].render(record)


class RenderError(ValueError):
    """A render that cannot be made as asked (scenes the manifest lacks, an occupied output folder)."""


RENDER_MARKER = ".graspsam_render.json"


def render_dataset(manifest: str | Path | Manifest, out: str | Path, config: RenderConfig | None = None,
                   progress: Callable[[int, int], None] | None = None,
                   overwrite: bool = False) -> dict[str, Any]:
    """Render every scene of ``manifest`` (or the first ``config.scenes``) into ``out``; returns a summary.

    The output depends only on the manifest and ``config``: rendering twice gives the same files. A
    manifest that lacks any of the scenes asked for is refused (annotate them first), and so is an
    ``out`` that holds anything but a render of the same manifest with the same options (the loaders
    read every file they find, so stale files would mix with new ones); ``overwrite`` replaces an
    earlier render (a folder with the render marker, never another folder).
    """
    import hashlib
    import json
    import shutil


    config = config or RenderConfig()
    m = manifest if isinstance(manifest, Manifest) else read_manifest(manifest)
    count = m.scenes_requested if config.scenes is None else min(config.scenes, m.scenes_requested)
    records = [s for s in m.scenes if int(s["index"]) < count]
    missing = sorted(set(range(count)) - {int(s["index"]) for s in records})
    if missing:
        raise RenderError(f"the manifest lacks scenes {missing[:10]}{'...' if len(missing) > 10 else ''} "
                          f"of the first {count}: annotate them first (or render fewer with --scenes)")
    out = Path(out)
    content = json.dumps([m.header["generator"], records], sort_keys=True, separators=(",", ":"))
    marker = {"manifest_sha256": hashlib.sha256(content.encode()).hexdigest(), "scenes": count,
              "image_size": config.image_size, "seed": config.seed,
              "appearance": config.appearance.to_dict() if config.appearance is not None else None}
    if out.exists() and any(out.iterdir()):
        previous = out / RENDER_MARKER
        same = previous.is_file() and json.loads(previous.read_text()) == marker
        if not same and previous.is_file() and overwrite:
            shutil.rmtree(out)
        elif not same:
            why = ("holds another render (other manifest or options); pass overwrite (--overwrite) to "
                   "replace it" if previous.is_file() else "is not empty and holds no render")
            raise RenderError(f"{out} {why}: stale files would mix with the new ones")
    out.mkdir(parents=True, exist_ok=True)
    (out / RENDER_MARKER).write_text(json.dumps(marker, indent=1))
    generator = dict(m.header["generator"])
    t0 = time.perf_counter()
    done: dict[int, list[dict[str, Any]]] = {}
    for k, (index, samples) in enumerate(_render_all(out, generator, config, records), 1):
        done[index] = samples
        if progress is not None:
            progress(k, len(records))
    samples = [s for i in sorted(done) for s in done[i]]
    n_seen, n_unseen = write_split_files(out, samples)
    elapsed = time.perf_counter() - t0
    return {"out": str(out), "kind": m.kind, "layout": m.layout, "scenes": len(records),
            "complete": count == m.scenes_requested,
            "scenes_without_grasps": sum(1 for v in done.values() if not v), "samples": len(samples),
            "base": n_seen, "new": n_unseen, "image_size": config.image_size or m.image_size,
            "appearance": (config.appearance.to_dict() if config.appearance is not None else None),
            "seed": config.seed, "seconds": round(elapsed, 2),
            "scenes_per_second": round(len(records) / elapsed, 2) if records and elapsed > 0 else None}


def _render_all(out: Path, generator: dict[str, Any], config: RenderConfig,
                records: list[dict[str, Any]]) -> Iterator[tuple[int, list[dict[str, Any]]]]:
    if not records:
        return
    if config.workers == 1 or len(records) < 2:
        renderer = SceneRenderer(out, generator, config)
        try:
            for record in records:
                yield int(record["index"]), renderer.render(record)
        finally:
            renderer.close()
        return
    ctx = mp.get_context("spawn")  # a forked child would inherit the parent's Bullet state
    with ctx.Pool(min(config.workers, len(records)), initializer=_worker_init,
                  initargs=(str(out), generator, config)) as pool:
        yield from pool.imap_unordered(_worker_render, records, chunksize=4)

