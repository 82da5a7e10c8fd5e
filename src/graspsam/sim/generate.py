"""Dataset generation: scenes -> trials -> files, parallel, sharded and resumable.

Scene ``i`` of a run is a pure function of ``(config, i)``:

* single: the object pool (a set and split, see :mod:`graspsam.sim.objects`) is shuffled once with
  the seed; scene ``i`` shows object ``order[i % n]`` as view ``i // n`` (Jacquard's ``<v>``), so
  the first ``n`` scenes cover every object once, the next ``n`` add a second view, and so on;
* clutter: the objects are drawn from the pool with ``rng([seed, i])``.

Scene parameters, placement and trials draw from generators seeded with ``[seed, i, ...]``, so the
output does not depend on the number of workers or shards, and scene ``i`` never depends on ``N``:
asking for more scenes later extends a dataset.

Resuming: a scene is finished when its completion marker ``<out>/.graspsam_sim/done/<i>.json`` exists
(written atomically after all its files). A rerun skips finished scenes and redoes the others; since a
scene is deterministic, redoing one whose files were half-written overwrites them with the same
content. Nothing is duplicated or lost. ``--shard i/N`` takes the scenes with ``index % N == i``, so a
cluster job array of N tasks covers the run with no overlap; the split files are rebuilt from all
markers at the end of every run (rerun any shard once all are done to refresh them).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from graspsam.sim.annotate import AnnotationConfig, annotate_scene
from graspsam.sim.gripper import Gripper
from graspsam.sim.manifest import (
    Manifest,
    ManifestError,
    make_header,
    merge_scenes,
    read_manifest,
    write_manifest,
)
from graspsam.sim.objects import ObjectSpec, object_set
from graspsam.sim.render import RenderConfig, SceneRenderer, scene_record
from graspsam.sim.scenes import SceneConfig, build_scene, draw_objects
from graspsam.sim.world import World
from graspsam.sim.writers import _atomic_write, write_split_files

STATE_DIR = ".graspsam_sim"
# Settings that change the content of a scene: a resumed run must use the same ones.
_CONTENT_KEYS = ("kind", "seed", "image_size", "objects", "split", "candidates_per_object",
                 "randomize_appearance", "min_objects", "max_objects")


@dataclass
class GenerateConfig:
    kind: str = "single"
    scenes: int = 10
    seed: int = 0
    image_size: int | None = None  # None: 1024 single (Jacquard), 416 clutter (Grasp-Anything)
    objects: str = "random_urdfs"  # object set: random_urdfs | everyday | all | tools
    split: str = "base"  # base | new | all (training data: base)
    candidates_per_object: int | None = None  # None: 32 single, 12 clutter
    randomize_appearance: bool = True
    min_objects: int = 1
    max_objects: int = 6
    workers: int = 1
    shard: tuple[int, int] = (0, 1)

    def __post_init__(self) -> None:
        if self.kind not in ("single", "clutter"):
            raise ValueError(f"kind must be 'single' or 'clutter', got {self.kind!r}")
        if self.scenes < 0:
            raise ValueError(f"scenes must be >= 0, got {self.scenes}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        i, n = self.shard
        if not (n >= 1 and 0 <= i < n):
            raise ValueError(f"shard must be i/N with 0 <= i < N, got {i}/{n}")
        if self.candidates_per_object is None:
            self.candidates_per_object = 32 if self.kind == "single" else 12
        SceneConfig(kind=self.kind, image_size=self.image_size, min_objects=self.min_objects,
                    max_objects=self.max_objects)  # validates the rest

    def scene_config(self) -> SceneConfig:
        return SceneConfig(kind=self.kind, image_size=self.image_size, min_objects=self.min_objects,
                           max_objects=self.max_objects, randomize_appearance=self.randomize_appearance)

    def content(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: d[k] for k in _CONTENT_KEYS}


def parse_shard(text: str) -> tuple[int, int]:
    """'i/N' -> (i, N), 0-based."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard must look like i/N (e.g. 0/4), got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--shard i/N needs 0 <= i < N, got {text!r}")
    return i, n


def plan_objects(config: GenerateConfig, pool: list[ObjectSpec], index: int) -> tuple[list[ObjectSpec], int]:
    """The objects of scene ``index`` and its view number (single scenes; 0 for clutter)."""
    if config.kind == "single":
        order = np.random.default_rng([config.seed, 7]).permutation(len(pool))
        return [pool[int(order[index % len(pool)])]], index // len(pool)
    rng = np.random.default_rng([config.seed, index, 3])
    return draw_objects(pool, config.scene_config(), rng), 0


def generator_settings(config: GenerateConfig) -> dict[str, Any]:
    """What decides a scene's content, with the image size resolved: a manifest's ``generator``."""
    return {**config.content(), "image_size": config.scene_config().size}


# ------------------------------------------------------------------------------------------------
# One scene
# ------------------------------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}


def _worker_init(config: GenerateConfig, out: str | None, pool_worker: bool = False) -> None:
    import signal


    if pool_worker:
        # Ctrl-C reaches every process of the group: the parent alone handles it (saves what is
        # finished and terminates the pool); a worker interrupted mid-task would leave it waiting.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    _WORKER["world"] = World()
    _WORKER["config"] = config
    _WORKER["out"] = Path(out) if out is not None else None
    _WORKER["pool"] = object_set(config.objects, config.split)
    if out is not None:

        _WORKER["renderer"] = SceneRenderer(out, generator_settings(config), RenderConfig(),
                                            world=_WORKER["world"])


def annotate_scene_record(index: int) -> dict[str, Any]:
    """Build and annotate scene ``index`` in this worker (the physics); returns its manifest record."""

    world, config, pool = (_WORKER[k] for k in ("world", "config", "pool"))
    objects, view = plan_objects(config, pool, index)
    try:
        scene = build_scene(world, objects, config.scene_config(),
                            np.random.SeedSequence([config.seed, index]))
    except RuntimeError as exc:
        # Deterministic (same seed, same outcome), so retrying on resume would fail again: the scene
        # is recorded as finished without objects, with the reason.
        return {"index": index, "view": view, "scene_seed": None, "error": str(exc),
                "tried_objects": [o.name for o in objects], "objects": [], "camera": None,
                "lighting": None, "table": None, "grasps": []}
    gripper = Gripper(world)
    ann_cfg = AnnotationConfig(candidates_per_object=config.candidates_per_object)
    annotations = annotate_scene(scene, gripper, np.random.default_rng([config.seed, index, 1]), ann_cfg)
    return scene_record(scene, annotations, index, view)


def record_stats(record: dict[str, Any]) -> dict[str, int]:
    """candidates / trials / skipped / positives / negatives of one scene record."""

    stats = Manifest({}, [record]).stats()
    return {k: stats[k] for k in ("candidates", "trials", "skipped", "positives", "negatives")}


def _timed_record(index: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    record = annotate_scene_record(index)
    return {"index": index, "record": record, "seconds": round(time.perf_counter() - t0, 3)}


def generate_scene(index: int) -> dict[str, Any]:
    """Annotate scene ``index``, render it from its record and write its files; returns the completion
    record (also written as the scene's marker)."""
    t0 = time.perf_counter()
    record = annotate_scene_record(index)
    samples = [] if "error" in record else _WORKER["renderer"].render(record)
    names = [o["name"] for o in record["objects"]] or record.get("tried_objects", [])
    done = {"index": index, "objects": names, "samples": samples, "stats": record_stats(record),
            "seconds": round(time.perf_counter() - t0, 3), "record": record}
    if "error" in record:
        done["error"] = record["error"]
    _atomic_write(marker_path(_WORKER["out"], index), json.dumps(done).encode())
    return done


def marker_path(out: Path, index: int) -> Path:
    return Path(out) / STATE_DIR / "done" / f"{index:07d}.json"


def finished(out: Path) -> dict[int, dict[str, Any]]:
    done = {}
    folder = Path(out) / STATE_DIR / "done"
    if folder.is_dir():
        for path in sorted(folder.glob("*.json")):
            done[int(path.stem)] = json.loads(path.read_text())
    return done


# ------------------------------------------------------------------------------------------------
# The run
# ------------------------------------------------------------------------------------------------
MANIFEST_NAME = "manifest.jsonl.gz"


def _check_settings(out: Path, config: GenerateConfig) -> None:
    path = out / STATE_DIR / "config.json"
    if path.is_file():
        old = json.loads(path.read_text())
        diff = {k: (old.get(k), v) for k, v in config.content().items() if old.get(k) != v}
        if diff:
            raise ValueError(f"{out} holds a run with other settings ({diff}: stored, requested); "
                             "use another output folder or the same settings")
    else:
        _atomic_write(path, json.dumps(config.content(), indent=1).encode())


def generate(out: str | Path, config: GenerateConfig,
             progress: Callable[[int, int, dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Generate the missing scenes of this shard into ``out``; returns a summary of the whole folder.

    Each scene is annotated (physics) and then drawn from its manifest record, the path
    ``graspsam sim render`` takes, so a dataset and its manifest (``<out>/manifest.jsonl.gz``, every
    finished scene) always agree.
    """

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_settings(out, config)
    shard_i, shard_n = config.shard
    mine = [i for i in range(config.scenes) if i % shard_n == shard_i]
    done = finished(out)
    todo = [i for i in mine if i not in done]
    t0 = time.perf_counter()
    for k, record in enumerate(_run(out, config, todo, generate_scene), 1):
        done[record["index"]] = record
        if progress is not None:
            progress(k, len(todo), record)
    elapsed = time.perf_counter() - t0
    samples = [s for i in sorted(done) for s in done[i]["samples"]]
    n_seen, n_unseen = write_split_files(out, samples)
    without = sorted(i for i, d in done.items() if "record" not in d)
    if not without:
        write_manifest(out / MANIFEST_NAME, Manifest(make_header(generator_settings(config), config.scenes),
                                                     [done[i]["record"] for i in sorted(done)]))
    else:  # finished by a graspsam that kept no records: their physics is not known any more
        print(f"warning: {len(without)} finished scenes of {out} (first {without[:5]}) have no manifest "
              f"record; {MANIFEST_NAME} is not written (annotate into a new folder to get one)",
              file=sys.stderr)
    totals = {k: sum(r["stats"][k] for r in done.values())
              for k in ("candidates", "trials", "skipped", "positives", "negatives")}
    return {
        "out": str(out), "kind": config.kind, "scenes_requested": config.scenes,
        "shard": f"{shard_i}/{shard_n}", "scenes_this_run": len(todo), "scenes_done": len(done),
        "scenes_without_grasps": sum(1 for r in done.values() if not r["samples"]),
        "scenes_failed": sum(1 for r in done.values() if "error" in r),
        "samples": len(samples), "base": n_seen, "new": n_unseen, **totals,
        "positive_rate_of_trials": totals["positives"] / totals["trials"] if totals["trials"] else None,
        "positive_rate_of_candidates": (totals["positives"] / totals["candidates"]
                                        if totals["candidates"] else None),
        "seconds": round(elapsed, 2),
        "scenes_per_minute": round(60 * len(todo) / elapsed, 2) if todo and elapsed > 0 else None,
    }


def annotate(manifest: str | Path, config: GenerateConfig,
             progress: Callable[[int, int, dict[str, Any]], None] | None = None,
             save_every_seconds: float = 60.0) -> dict[str, Any]:
    """Run the physics of the missing scenes of this shard and write their records to ``manifest``.

    Resumable and extendable: the scenes already in an existing manifest (written with the same
    settings) are kept and skipped, and the file is rewritten with every finished scene at least every
    ``save_every_seconds`` and at the end, so an interrupted run loses at most that much work.
    """

    path = Path(manifest)
    settings = generator_settings(config)
    header = make_header(settings, config.scenes)

    def merged_with_disk(fresh: list[dict[str, Any]]) -> Manifest:
        """What the file holds now (other shards may have written it since) plus ``fresh``."""
        if not path.exists():
            return Manifest(header, list(fresh))
        old = read_manifest(path)
        diff = {k: (old.header["generator"].get(k), v) for k, v in settings.items()
                if old.header["generator"].get(k) != v}
        if diff:
            raise ManifestError(f"{path} holds scenes made with other settings ({diff}: stored, requested); "
                                "use another manifest path or the same settings")
        ours, theirs = header["written_by"].get("bullet_api"), old.header["written_by"].get("bullet_api")
        if ours != theirs:
            raise ManifestError(f"{path} was annotated with Bullet API {theirs}, this machine has {ours}: "
                                "scenes of two physics versions are not mixed; use another manifest path")
        requested = max(old.scenes_requested, config.scenes)
        return Manifest({**old.header, "scenes_requested": requested}, merge_scenes(old.scenes, fresh))

    with _manifest_lock(path):
        have = set(merged_with_disk([]).indices())
    shard_i, shard_n = config.shard
    todo = [i for i in range(config.scenes) if i % shard_n == shard_i and i not in have]
    fresh: list[dict[str, Any]] = []
    t0 = last_save = time.perf_counter()

    def save() -> None:
        # Under the lock, merged with what is on disk: shards of one run (--shard i/N) may share the file.
        with _manifest_lock(path):
            write_manifest(path, merged_with_disk(fresh))

    try:
        for k, done in enumerate(_run(None, config, todo, _timed_record), 1):
            fresh.append(done["record"])
            if progress is not None:
                progress(k, len(todo), {**done, "objects": [o["name"] for o in done["record"]["objects"]],
                                        "stats": record_stats(done["record"])})
            if time.perf_counter() - last_save >= save_every_seconds:
                save()
                last_save = time.perf_counter()
    finally:
        save()
    elapsed = time.perf_counter() - t0
    result = read_manifest(path)
    return {"manifest": str(path), "kind": config.kind, "scenes_requested": result.scenes_requested,
            "scenes_this_run": len(todo), "scenes": len(result.scenes), "complete": result.complete,
            "scenes_failed": sum(1 for s in result.scenes if "error" in s), **result.stats(),
            "bytes": path.stat().st_size, "seconds": round(elapsed, 2),
            "scenes_per_minute": round(60 * len(todo) / elapsed, 2) if todo and elapsed > 0 else None}


@contextmanager
def _manifest_lock(path: Path) -> Iterator[None]:
    """An exclusive lock on ``<manifest>.lock`` (POSIX advisory; shards on one file system)."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _run(out: Path | None, config: GenerateConfig, todo: list[int],
         task: Callable[[int], dict[str, Any]]) -> Iterator[dict[str, Any]]:
    if not todo:
        return
    if config.workers == 1:
        _worker_init(config, str(out) if out is not None else None)
        try:
            for i in todo:
                yield task(i)
        finally:
            _WORKER.pop("world").close()
        return
    # spawn: a forked child would inherit the parent's Bullet state and thread locks.
    ctx = mp.get_context("spawn")
    with ctx.Pool(min(config.workers, len(todo)), initializer=_worker_init,
                  initargs=(config, str(out) if out is not None else None, True)) as pool:
        yield from pool.imap_unordered(task, todo, chunksize=1)


def print_progress(k: int, n: int, record: dict[str, Any]) -> None:
    s = record["stats"]
    print(f"[{k}/{n}] scene {record['index']}: {len(record['objects'])} object(s), "
          f"{s['positives']}/{s['trials']} trials positive, {record['seconds']:.1f} s", file=sys.stderr)
