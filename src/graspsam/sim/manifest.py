"""Scene manifests: everything physics decided about a simulated dataset, without a single pixel.

Generating a dataset has two stages of very different cost. The physics (dropping objects, settling
them, trying every candidate grasp with the simulated gripper) takes seconds a scene; drawing the
pictures from the settled scene takes milliseconds. A manifest keeps the result of the physics, so the
pictures can be drawn again at any time, at another size or with another appearance, without a trial:

* ``graspsam sim annotate MANIFEST ...`` runs the physics and writes the manifest;
* ``graspsam sim render MANIFEST OUT ...`` draws the dataset files from it (:mod:`graspsam.sim.render`).

The file is gzip-compressed JSON Lines: a header line, then one line per scene, in scene order::

    {"format": "graspsam.sim.manifest", "version": 1, "layout": "jacquard", "generator": {...}, ...}
    {"index": 0, "view": 0, "objects": [...], "camera": {...}, "lighting": {...}, "table": {...},
     "grasps": [{"candidates": [[x, y, angle, width, jaw], ...], "anchors": [[x, y, z, yaw, opening], ...],
                 "outcomes": ["lifted", "not_lifted", "skipped:finger", ...]}, ...]}

Per scene, per object: its settled pose (Bullet's base position and xyzw quaternion), the colour it
was given and its prompt phrase; per candidate grasp, the image rectangle (pixels of the annotated
camera, the package's convention: radians counter-clockwise on screen), the same grasp in the world
(the surface point under its centre, the closing direction and the opening, metres; what lets a
render from another camera place the rectangle again) and the outcome of its trial. A candidate
succeeded if and only if its outcome is ``"lifted"``; ``"skipped:<why>"`` marks one the geometric
pre-check ruled out, ``"untried"`` one an annotation that stops after enough positives never tried
(neither is positive or negative). Floats are written with Python's shortest exact
representation, so a manifest read back gives the same float64 values bit for bit.

The gzip stream is written with no file name and a zero timestamp, so the same scenes always give the
same bytes (a committed manifest changes only when its content does).
"""

from __future__ import annotations

import gzip
import io
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from graspsam import __version__

FORMAT = "graspsam.sim.manifest"
VERSION = 1
LAYOUTS = {"single": "jacquard", "clutter": "grasp_anything"}
SUCCESS = "lifted"
FAILURES = ("not_lifted", "dropped", "wrong_object", "no_target")
SKIPPED_PREFIX = "skipped:"
# Every scene record has these; a record that lacks one was not written by this module.
_SCENE_KEYS = ("index", "objects", "camera", "lighting", "table", "grasps")


class ManifestError(ValueError):
    """A manifest that cannot be read: not one, a newer or foreign format, or a malformed line."""


@dataclass
class Manifest:
    """The header (what generated the scenes) and the scene records, sorted by index."""

    header: dict[str, Any]
    scenes: list[dict[str, Any]] = field(default_factory=list)

    @property
    def kind(self) -> str:
        return str(self.header["generator"]["kind"])

    @property
    def seed(self) -> int:
        return int(self.header["generator"]["seed"])

    @property
    def layout(self) -> str:
        return str(self.header["layout"])

    @property
    def image_size(self) -> int:
        return int(self.header["generator"]["image_size"])

    @property
    def scenes_requested(self) -> int:
        return int(self.header["scenes_requested"])

    @property
    def complete(self) -> bool:
        """Every scene index below ``scenes_requested`` is present."""
        return {s["index"] for s in self.scenes} >= set(range(self.scenes_requested))

    def indices(self) -> list[int]:
        return [int(s["index"]) for s in self.scenes]

    def stats(self) -> dict[str, int]:
        """Counts over every candidate of every scene: trials, skipped, positives, negatives."""
        out = dict.fromkeys(("scenes", "objects", "candidates", "trials", "skipped", "positives",
                             "negatives"), 0)
        for scene in self.scenes:
            out["scenes"] += 1
            out["objects"] += len(scene["objects"])
            for grasps in scene["grasps"]:
                for outcome in grasps["outcomes"]:
                    out["candidates"] += 1
                    if outcome == "untried":  # an annotation told to stop after enough positives
                        continue
                    if outcome.startswith(SKIPPED_PREFIX):
                        out["skipped"] += 1
                        continue
                    out["trials"] += 1
                    out["positives" if outcome == SUCCESS else "negatives"] += 1
        return out


def make_header(generator: dict[str, Any], scenes_requested: int) -> dict[str, Any]:
    """The header line: format, version, layout, the settings that decide the scenes' content."""

    try:
        import pybullet

        bullet = str(pybullet.getAPIVersion())
    except ImportError:  # pragma: no cover - headers are made where the physics ran
        bullet = None
    return {"format": FORMAT, "version": VERSION, "layout": LAYOUTS[generator["kind"]],
            "generator": dict(generator), "scenes_requested": int(scenes_requested),
            "written_by": {"graspsam": __version__, "bullet_api": bullet}}


def write_manifest(path: str | Path, manifest: Manifest) -> None:
    """Write atomically (temporary name, then rename), scenes sorted by index, bytes reproducible."""
    path = Path(path)
    scenes = sorted(manifest.scenes, key=lambda s: int(s["index"]))
    indices = [int(s["index"]) for s in scenes]
    if len(set(indices)) != len(indices):
        raise ManifestError(f"{path}: duplicate scene indices in the records to write")
    header = {**manifest.header, "scenes": len(scenes)}
    raw = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0, compresslevel=9) as gz:
        gz.write(_line(header))
        for scene in scenes:
            gz.write(_line(scene))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(raw.getvalue())
            fh.flush()
            os.fsync(fh.fileno())  # on disk before it replaces the manifest: a crash keeps one whole file
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def _line(obj: dict[str, Any]) -> bytes:
    return (json.dumps(obj, separators=(",", ":"), allow_nan=False) + "\n").encode()


def read_manifest(path: str | Path) -> Manifest:
    """Read and check a manifest; refuses, naming the file and the reason, anything this version
    cannot read (not gzip, not a manifest, another format, a newer version, a malformed scene)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"manifest not found: {path}")
    try:
        with gzip.open(path, "rt", encoding="utf-8") as fh:
            lines = fh.read().splitlines()
    except (OSError, EOFError, UnicodeDecodeError) as exc:
        raise ManifestError(f"{path}: not a gzip-compressed manifest ({exc})") from exc
    if not lines:
        raise ManifestError(f"{path}: empty manifest (no header line)")
    header = _parse(path, 1, lines[0])
    if header.get("format") != FORMAT:
        raise ManifestError(f"{path}: not a graspsam scene manifest (format {header.get('format')!r}, "
                            f"expected {FORMAT!r})")
    version = header.get("version")
    if not isinstance(version, int) or version < 1:
        raise ManifestError(f"{path}: manifest version {version!r} is not a positive integer")
    if version > VERSION:
        raise ManifestError(f"{path}: manifest version {version} is newer than this graspsam reads "
                            f"(up to {VERSION}); upgrade graspsam to read it")
    generator = header.get("generator")
    if not isinstance(generator, dict) or generator.get("kind") not in LAYOUTS:
        raise ManifestError(f"{path}: the header's generator settings are missing or name no known kind")
    if header.get("layout") != LAYOUTS[generator["kind"]]:
        raise ManifestError(f"{path}: layout {header.get('layout')!r} does not match kind "
                            f"{generator['kind']!r}")
    scenes = []
    for number, text in enumerate(lines[1:], start=2):
        if not text.strip():
            continue
        scene = _parse(path, number, text)
        missing = [k for k in _SCENE_KEYS if k not in scene]
        if missing:
            raise ManifestError(f"{path}, line {number}: scene record lacks {missing}")
        if len(scene["grasps"]) != len(scene["objects"]):
            raise ManifestError(f"{path}, line {number}: {len(scene['objects'])} objects but "
                                f"{len(scene['grasps'])} grasp lists")
        try:
            for grasps in scene["grasps"]:
                n = len(grasps["candidates"])
                if len(grasps["outcomes"]) != n or len(grasps["anchors"]) != n:
                    raise ManifestError(f"{path}, line {number}: candidates, anchors and outcomes differ "
                                        "in length")
                if not all(isinstance(o, str) for o in grasps["outcomes"]):
                    raise ManifestError(f"{path}, line {number}: an outcome is not a string")
        except (KeyError, TypeError) as exc:
            raise ManifestError(f"{path}, line {number}: malformed grasp entry ({exc!r})") from exc
        scenes.append(scene)
    if "scenes" in header and header["scenes"] != len(scenes):
        raise ManifestError(f"{path}: the header announces {header['scenes']} scenes but the file holds "
                            f"{len(scenes)} (truncated?)")
    indices = [int(s["index"]) for s in scenes]
    if indices != sorted(set(indices)):
        raise ManifestError(f"{path}: scene indices are not strictly increasing")
    return Manifest(header, scenes)


def _parse(path: Path, number: int, text: str) -> dict[str, Any]:
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ManifestError(f"{path}, line {number}: not JSON ({exc.msg})") from exc
    if not isinstance(obj, dict):
        raise ManifestError(f"{path}, line {number}: expected a JSON object, got {type(obj).__name__}")
    return obj


def merge_scenes(existing: Iterable[dict[str, Any]], new: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Scenes of both, by index; a new record replaces an existing one of the same index."""
    by_index = {int(s["index"]): s for s in existing}
    by_index.update({int(s["index"]): s for s in new})
    return [by_index[i] for i in sorted(by_index)]
