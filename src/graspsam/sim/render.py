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
from graspsam.sim.manifest import SKIPPED_PREFIX, SUCCESS, Manifest, read_manifest
from graspsam.sim.objects import ObjectSpec, object_set
from graspsam.sim.scenes import Scene, SceneObject
from graspsam.sim.world import Camera, Lighting, TableAppearance, World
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
    from graspsam.sim.gripper import world_grasp_from_pixels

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


def _annotation(cands: Grasps, labels: list[str]) -> ObjectAnnotation:
    """Positives (``lifted``) and negatives (failed trials) of candidates with their outcome labels."""
    pos = [k for k, o in enumerate(labels) if o == SUCCESS]
    neg = [k for k, o in enumerate(labels)
           if o != SUCCESS and o != "untried" and not o.startswith(SKIPPED_PREFIX)]
    skipped = sum(1 for o in labels if o.startswith(SKIPPED_PREFIX))
    outcomes = [({"candidate": k, "skipped": o[len(SKIPPED_PREFIX):]} if o.startswith(SKIPPED_PREFIX)
                 else {"candidate": k, "success": o == SUCCESS, "reason": o})
                for k, o in enumerate(labels) if o != "untried"]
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

    Each rectangle's centre and jaw ends are its world anchor (surface point, closing axis, opening)
    projected into the new image; the jaw (finger width) scales with the focal length over depth.
    Unchanged rectangles when ``new`` equals ``old`` up to the image size (a pure scaling).
    """
    if not len(grasps):
        return grasps
    a = np.asarray(anchors, dtype=np.float64).reshape(-1, 5)
    centre = a[:, :3]
    axis = np.stack([np.cos(a[:, 3]), np.sin(a[:, 3]), np.zeros(len(a))], axis=1) * (a[:, 4:5] / 2)
    uv = new.project(centre)
    ends = new.project(np.concatenate([centre - axis, centre + axis]))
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
                           new: Camera, factor: float) -> list[ObjectAnnotation]:
    """The annotations in the pixels of the camera that drew the images: ``new`` if it moved, else the
    recorded camera at ``factor`` times the size."""
    out = []
    for ann, grasps in zip(annotations, record["grasps"]):
        cands = ann.candidates if ann.candidates is not None else Grasps.empty()
        if new is not old:
            cands = reproject_grasps(cands, np.asarray(grasps["anchors"]), old, new)
        else:
            cands = scale_grasps(cands, factor)
        out.append(_annotation(cands, grasps["outcomes"]))
    return out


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
        from graspsam.sim.writers import GraspAnythingWriter, JacquardWriter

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
            from graspsam.sim.appearance import sample_look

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
                                             size / recorded.width)
        if moved:
            annotations = [_visible_only(a, scene, k) for k, a in enumerate(annotations)]
        if look is not None:
            from graspsam.sim.appearance import apply_sensor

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
    """Under a moved camera: no sample for an object it barely sees, and no rectangle whose centre left
    the image (the annotation camera saw every kept object, this one may not)."""
    h, w = scene.rendering.segmentation.shape
    if int(scene.mask(k).sum()) < min_pixels:
        return ObjectAnnotation(Grasps.empty(), Grasps.empty(), ann.trials, ann.skipped, ann.outcomes,
                                ann.candidates)

    def inside(g: Grasps) -> Grasps:
        ok = (g.center[:, 0] >= 0) & (g.center[:, 0] < w) & (g.center[:, 1] >= 0) & (g.center[:, 1] < h)
        return g[ok] if len(g) else g

    return ObjectAnnotation(inside(ann.positives), inside(ann.negatives), ann.trials, ann.skipped,
                            ann.outcomes, ann.candidates)


_WORKER: dict[str, Any] = {}


def _worker_init(out: str, generator: dict[str, Any], config: RenderConfig) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C (see sim.generate)
    _WORKER["renderer"] = SceneRenderer(out, generator, config)


def _worker_render(record: dict[str, Any]) -> tuple[int, list[dict[str, Any]]]:
    return int(record["index"]), _WORKER["renderer"].render(record)


def render_dataset(manifest: str | Path | Manifest, out: str | Path, config: RenderConfig | None = None,
                   progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Render every scene of ``manifest`` (or the first ``config.scenes``) into ``out``; returns a summary.

    The output depends only on the manifest and ``config``: rendering twice gives the same files.
    """
    from graspsam.sim.writers import write_split_files

    config = config or RenderConfig()
    m = manifest if isinstance(manifest, Manifest) else read_manifest(manifest)
    records = [s for s in m.scenes if config.scenes is None or int(s["index"]) < config.scenes]
    if config.scenes is not None and len(records) < min(config.scenes, m.scenes_requested):
        wanted = set(range(min(config.scenes, m.scenes_requested)))
        missing = sorted(wanted - {int(s["index"]) for s in records})
        raise ValueError(f"the manifest lacks scenes {missing[:10]}{'...' if len(missing) > 10 else ''} "
                         f"of the first {config.scenes}: annotate them first")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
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

