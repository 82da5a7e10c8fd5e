"""Physics once, pictures many: scene manifests, rendering from them, appearance randomisation."""

from __future__ import annotations

import dataclasses
import gzip
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from graspsam.apps.cli import main
from graspsam.sim.annotate import AnnotationConfig, annotate_scene
from graspsam.sim.appearance import AppearanceConfig, load_appearance, preset, sample_look
from graspsam.sim.generate import GenerateConfig, annotate, generate
from graspsam.sim.gripper import Gripper
from graspsam.sim.manifest import VERSION, Manifest, ManifestError, read_manifest, write_manifest
from graspsam.sim.render import (
    RenderConfig,
    RenderError,
    camera_from_record,
    rebuild_scene,
    render_dataset,
    reproject_grasps,
    scene_record,
)
from graspsam.sim.scenes import SceneConfig, build_scene
from graspsam.sim.world import World
from graspsam.structures.grasps import Grasps

pytestmark = pytest.mark.sim

SINGLE = dict(kind="single", seed=5, split="all", image_size=96, candidates_per_object=4)
CLUTTER = dict(kind="clutter", seed=3, image_size=96, candidates_per_object=3, min_objects=3, max_objects=4)


def _tree(root):
    """{relative path: bytes} of every dataset file (the generator's and renderer's bookkeeping excluded)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and ".graspsam_sim" not in p.parts
            and p.name not in ("manifest.jsonl.gz", ".graspsam_render.json")}


@pytest.fixture(scope="module")
def single_manifest(tmp_path_factory):
    path = tmp_path_factory.mktemp("m") / "single.jsonl.gz"
    annotate(path, GenerateConfig(scenes=3, **SINGLE))
    return path


@pytest.fixture(scope="module")
def clutter_manifest(tmp_path_factory):
    path = tmp_path_factory.mktemp("m") / "clutter.jsonl.gz"
    annotate(path, GenerateConfig(scenes=2, **CLUTTER))
    return path


# ------------------------------------------------------------------------------------------------ manifest
def test_manifest_round_trip_is_exact_and_reproducible(single_manifest, tmp_path):
    m = read_manifest(single_manifest)
    assert m.header["version"] == VERSION and m.layout == "jacquard" and m.complete
    assert m.indices() == [0, 1, 2] and m.image_size == 96
    stats = m.stats()
    assert stats["trials"] + stats["skipped"] == stats["candidates"] == 4 * stats["objects"]
    assert stats["positives"] + stats["negatives"] == stats["trials"]
    again = tmp_path / "again.jsonl.gz"
    write_manifest(again, Manifest(m.header, m.scenes))
    assert again.read_bytes() == single_manifest.read_bytes()  # no timestamp, no file name, sorted
    assert read_manifest(again).scenes == m.scenes  # floats come back bit for bit


def test_a_second_annotation_gives_the_same_bytes(single_manifest, tmp_path):
    other = tmp_path / "other.jsonl.gz"
    annotate(other, GenerateConfig(scenes=3, workers=2, **SINGLE))
    assert other.read_bytes() == single_manifest.read_bytes()


def test_annotate_extends_and_refuses_other_settings(single_manifest, tmp_path):
    path = tmp_path / "grow.jsonl.gz"
    annotate(path, GenerateConfig(scenes=2, **SINGLE))
    first = read_manifest(path)
    assert first.indices() == [0, 1] and first.complete  # 2 of 2 requested
    summary = annotate(path, GenerateConfig(scenes=3, **SINGLE))
    assert summary["scenes_this_run"] == 1 and summary["complete"]
    assert read_manifest(path).scenes == read_manifest(single_manifest).scenes
    with pytest.raises(ManifestError, match="other settings"):
        annotate(path, GenerateConfig(scenes=3, **{**SINGLE, "seed": 6}))


def _rewrite(path, header_update=None, scenes=None, raw_lines=None):
    m = read_manifest(path)
    lines = raw_lines if raw_lines is not None else (
        [json.dumps({**m.header, **(header_update or {})})] + [json.dumps(s) for s in (scenes or m.scenes)])
    out = path.with_name("edited.jsonl.gz")
    with gzip.open(out, "wt") as fh:
        fh.write("\n".join(lines) + "\n")
    return out


@pytest.mark.parametrize("edit, message", [
    ({"version": VERSION + 1}, "newer than this graspsam reads"),
    ({"format": "someone.else"}, "not a graspsam scene manifest"),
    ({"version": "1"}, "not a positive integer"),
    ({"layout": "grasp_anything"}, "does not match kind"),
    ({"scenes": 7}, "truncated"),
])
def test_foreign_newer_or_damaged_manifests_are_refused(single_manifest, edit, message):
    with pytest.raises(ManifestError, match=message):
        read_manifest(_rewrite(single_manifest, edit))


def test_malformed_files_are_refused_with_the_reason(single_manifest, tmp_path, capsys):
    plain = tmp_path / "plain.jsonl.gz"
    plain.write_text('{"format": "graspsam.sim.manifest"}\n')
    with pytest.raises(ManifestError, match="not a gzip"):
        read_manifest(plain)
    header = gzip.open(single_manifest, "rt").readline().strip()
    with pytest.raises(ManifestError, match="line 2: not JSON"):
        read_manifest(_rewrite(single_manifest,
                               raw_lines=[header.replace('"scenes":3', '"scenes":1'), "{oops"]))
    with pytest.raises(ManifestError, match="lacks"):
        read_manifest(_rewrite(single_manifest, raw_lines=[header.replace('"scenes":3', '"scenes":1'),
                                                           '{"index": 0}']))
    with pytest.raises(FileNotFoundError):
        read_manifest(tmp_path / "missing.jsonl.gz")
    assert main(["sim", "render", str(plain), "--out", str(tmp_path / "out")]) == 2
    assert "not a gzip-compressed manifest" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------ render
@pytest.mark.parametrize("names", [("ru003", "ru010", "ru040"), ("duck", "teddy", "mug")])
def test_a_rebuilt_scene_renders_what_the_physics_saw(names):
    """Objects placed at their recorded settled poses (no physics) give the same pixels, depth and
    masks as the scene the trials ran on, and the record is JSON-exact. The everyday URDFs have their
    centre of mass off the link frame (the recorded pose is the former)."""
    from graspsam.sim.render import object_lookup

    specs = object_lookup("all")
    cfg = SceneConfig(kind="clutter", image_size=96, min_objects=3, max_objects=3)
    with World() as world:
        scene = build_scene(world, [specs[n] for n in names], cfg, 4)
        ann = annotate_scene(scene, Gripper(world), np.random.default_rng(4),
                             AnnotationConfig(candidates_per_object=2))
        record = json.loads(json.dumps(scene_record(scene, ann, index=0, view=0)))
        rgb, depth = scene.rgb.copy(), scene.depth.copy()
        masks = [scene.mask(k).copy() for k in range(len(scene.objects))]
    with World() as fresh:
        again = rebuild_scene(fresh, record, "clutter", specs)
        np.testing.assert_array_equal(again.rgb, rgb)
        np.testing.assert_array_equal(again.depth, depth)
        for k, mask in enumerate(masks):
            np.testing.assert_array_equal(again.mask(k), mask)


@pytest.mark.parametrize("kind", ["single", "clutter"])
def test_generate_is_annotate_then_a_plain_render(kind, single_manifest, clutter_manifest, tmp_path):
    manifest, settings, n = ((single_manifest, SINGLE, 3) if kind == "single"
                             else (clutter_manifest, CLUTTER, 2))
    gen = tmp_path / "generated"
    generate(gen, GenerateConfig(scenes=n, **settings))
    assert (gen / "manifest.jsonl.gz").read_bytes() == manifest.read_bytes()
    rendered = tmp_path / "rendered"
    render_dataset(manifest, rendered)
    assert _tree(rendered) == _tree(gen)
    # ...and an all-off appearance config is the plain render, file for file.
    off = tmp_path / "off"
    render_dataset(manifest, off, RenderConfig(appearance=AppearanceConfig(), seed=9))
    assert _tree(off) == _tree(gen)


def test_a_tools_manifest_renders_anywhere_from_the_ids(tmp_path, monkeypatch):
    """Procedural objects are named by id in the manifest: a machine with an empty cache rebuilds
    the same URDFs and renders the same files as the generating run."""
    monkeypatch.setenv("GRASPSAM_CACHE", str(tmp_path / "cache_a"))
    settings = dict(SINGLE, objects="tools", split="base")
    gen = tmp_path / "generated"
    generate(gen, GenerateConfig(scenes=2, **settings))
    names = [o["name"] for r in read_manifest(gen / "manifest.jsonl.gz").scenes for o in r["objects"]]
    assert names and all(n.startswith("tl") for n in names)
    monkeypatch.setenv("GRASPSAM_CACHE", str(tmp_path / "cache_b"))
    rendered = tmp_path / "rendered"
    render_dataset(gen / "manifest.jsonl.gz", rendered)
    assert _tree(rendered) == _tree(gen)
    assert {f"{n}.urdf" for n in names} <= {p.name for p in (tmp_path / "cache_b").rglob("*.urdf")}


def test_render_is_deterministic_and_the_seed_matters(clutter_manifest, tmp_path):
    trees = []
    for name, seed, workers in (("a", 1, 1), ("b", 1, 2), ("c", 2, 1)):
        out = tmp_path / name
        render_dataset(clutter_manifest, out, RenderConfig(appearance=preset("randomized"), seed=seed,
                                                           workers=workers))
        trees.append(_tree(out))
    assert trees[0] == trees[1]  # same manifest and seed: the same bytes, however many workers
    assert trees[0] != trees[2]
    plain = tmp_path / "plain"
    render_dataset(clutter_manifest, plain)
    images = [k for k in trees[0] if k.startswith("image/")]
    assert images and all(trees[0][k] != _tree(plain)[k] for k in images)
    # The labels survive: the same samples (keys), the depth model's extra files only when asked for.
    assert sorted(trees[0]["splits/seen.txt"].split()) == sorted(_tree(plain)["splits/seen.txt"].split())
    assert any(k.startswith("stereo_depth/") for k in trees[0])
    assert not any(k.startswith("stereo_depth/") for k in _tree(plain))


SWITCHES = {
    "object_colour": True, "object_texture_probability": 1.0, "object_parts_probability": 1.0, "table": True,
    "background_probability": 1.0, "light": True, "camera": True, "exposure": True, "white_balance": 0.1,
    "blur_probability": 1.0, "noise_sigma": 5.0, "jpeg_probability": 1.0,
}


@pytest.mark.parametrize("switch", sorted(SWITCHES))
def test_each_randomisation_changes_the_picture_alone(switch, single_manifest, tmp_path):
    plain = tmp_path / "plain"
    render_dataset(single_manifest, plain, RenderConfig(scenes=1))
    one = tmp_path / switch
    look = AppearanceConfig(**{switch: SWITCHES[switch]})
    render_dataset(single_manifest, one, RenderConfig(scenes=1, seed=3, appearance=look))
    a, b = _tree(plain), _tree(one)
    rgb = [k for k in a if k.endswith("_RGB.png")]
    assert rgb and all(a[k] != b[k] for k in rgb), switch
    grasps = [k for k in a if k.endswith("_grasps.txt")]
    if switch != "camera":  # only a moved camera moves the rectangles
        assert all(a[k] == b[k] for k in grasps)
    else:
        assert all(a[k] != b[k] for k in grasps)


def test_object_parts_repaint_only_the_object_in_several_colours(single_manifest, tmp_path):
    from PIL import Image

    plain, parts = tmp_path / "plain", tmp_path / "parts"
    render_dataset(single_manifest, plain, RenderConfig(scenes=1))
    look = AppearanceConfig(object_parts_probability=1.0, object_parts=(3, 3))
    render_dataset(single_manifest, parts, RenderConfig(scenes=1, appearance=look))
    (rgb_path,) = sorted(plain.rglob("*_RGB.png"))
    a = np.asarray(Image.open(rgb_path)).astype(int)
    b = np.asarray(Image.open(parts / rgb_path.relative_to(plain))).astype(int)
    mask = np.asarray(Image.open(next(rgb_path.parent.glob("*_mask.png")))) > 0
    changed = np.abs(a - b).sum(axis=2) > 0
    assert changed.any() and not changed[~mask].any()  # the table and background stay as rendered
    # The object's own colour below the first cut (15-85 % of its pixels), painted ones above it.
    share = changed[mask].mean()
    assert 0.1 < share < 0.9, share
    grasps = sorted(plain.rglob("*_grasps.txt"))
    assert all(g.read_bytes() == (parts / g.relative_to(plain)).read_bytes() for g in grasps)


def test_depth_noise_switch_changes_only_the_stereo_depth(single_manifest, tmp_path):
    plain, noisy = tmp_path / "plain", tmp_path / "noisy"
    render_dataset(single_manifest, plain, RenderConfig(scenes=1))
    render_dataset(single_manifest, noisy, RenderConfig(scenes=1, appearance=AppearanceConfig(depth=True)))
    a, b = _tree(plain), _tree(noisy)
    assert {k for k in a if a[k] != b[k]} == {k for k in a if k.endswith("_stereo_depth.tiff")} != set()


@pytest.mark.parametrize("switch", sorted(SWITCHES))
def test_one_switch_off_leaves_the_other_draws_alone(switch, clutter_manifest):
    """Every part of a look is the same with one switch off as with all on, except that part."""
    record = read_manifest(clutter_manifest).scenes[0]
    camera = camera_from_record(record["camera"])
    everything = AppearanceConfig(depth=True, **SWITCHES)
    off = dataclasses.replace(everything, **{switch: getattr(AppearanceConfig(), switch)})
    a = sample_look(everything, record, camera, np.random.default_rng(7), "clutter")
    b = sample_look(off, record, camera, np.random.default_rng(7), "clutter")
    changed = {f.name for f in dataclasses.fields(a) if _differs(getattr(a, f.name), getattr(b, f.name))}
    expected = {"object_colour": {"colours"}, "object_texture_probability": {"textures"},
                "object_parts_probability": {"parts"},
                "table": {"table", "table_texture"}, "background_probability": {"background"},
                "light": {"lighting"}, "camera": {"camera"}, "exposure": {"gain", "gamma"},
                "white_balance": {"white_balance"}, "blur_probability": {"blur_sigma"},
                "noise_sigma": {"noise_sigma"}, "jpeg_probability": {"jpeg_quality"}}[switch]
    assert changed and changed <= expected, (switch, changed)


def _differs(x, y) -> bool:
    if hasattr(x, "pose") and hasattr(y, "pose"):
        return not np.array_equal(x.pose, y.pose) or x.fov_deg != y.fov_deg
    return x != y


def test_a_moved_camera_keeps_each_grasp_on_its_world_anchor(single_manifest):
    record = read_manifest(single_manifest).scenes[0]
    old = camera_from_record(record["camera"])
    rows = np.asarray(record["grasps"][0]["candidates"])
    anchors = np.asarray(record["grasps"][0]["anchors"])
    grasps = Grasps(rows[:, :2], rows[:, 2], rows[:, 3], rows[:, 4], 1.0)
    same = reproject_grasps(grasps, anchors, old, old)
    # The anchor is the surface point under the centre pixel; the jaws' midpoint is the centre under
    # perspective only to within a fraction of a pixel.
    np.testing.assert_allclose(same.center, grasps.center, atol=0.5)
    np.testing.assert_allclose(np.cos(2 * (same.angle - grasps.angle)), 1.0, atol=1e-5)
    np.testing.assert_allclose(same.width, grasps.width, rtol=1e-3)
    moved = sample_look(AppearanceConfig(camera=True), record, old, np.random.default_rng(1), "single").camera
    assert moved is not None and not np.allclose(moved.pose, old.pose)
    new = reproject_grasps(grasps, anchors, old, moved)
    assert not np.allclose(new.center, grasps.center, atol=1.0)  # the camera really moved
    # Back from the new image: the jaw ends meet the anchor's plane where the anchor's ends are.
    for g, a in zip(new, anchors):
        (cx, cy), axis = g.center[0], g.axis[0]
        ends = moved.intersect_plane(np.array([[cx, cy] - axis * g.width[0] / 2,
                                               [cx, cy] + axis * g.width[0] / 2]), a[2])
        direction = np.array([np.cos(a[3]), np.sin(a[3])]) * a[4] / 2
        expect = np.stack([a[:2] - direction, a[:2] + direction])
        if np.linalg.norm(ends[0, :2] - expect[0]) > np.linalg.norm(ends[0, :2] - expect[1]):
            expect = expect[::-1]  # a grasp's two jaws are interchangeable
        np.testing.assert_allclose(ends[:, :2], expect, atol=1e-6)


def test_distance_scale_backs_the_camera_off_with_the_same_draws(single_manifest):
    """distance_scale widens the annotated distance range by scaling it: the draws stay the same, the
    camera sits further from the same target, so objects shrink; (1, 1) is the annotated range."""
    from graspsam.sim.appearance import _table_target

    record = read_manifest(single_manifest).scenes[0]
    old = camera_from_record(record["camera"])
    target = _table_target(old)

    def look(scale):
        cfg = AppearanceConfig(camera=True, distance_scale=scale)
        return sample_look(cfg, record, old, np.random.default_rng(3), "single").camera

    near, unit, far = look((1.0, 1.0)), AppearanceConfig(camera=True), look((2.0, 2.0))
    same = sample_look(unit, record, old, np.random.default_rng(3), "single").camera
    np.testing.assert_array_equal(near.pose, same.pose)
    d_near = np.linalg.norm(near.position - target)
    d_far = np.linalg.norm(far.position - target)
    np.testing.assert_allclose(d_far, 2 * d_near, rtol=1e-6)
    np.testing.assert_allclose(near.pose[:3, 2], far.pose[:3, 2], atol=1e-9)  # same view direction
    for bad in [(0.0, 1.0), (2.0, 1.0), (1.0,)]:
        with pytest.raises(ValueError, match="distance_scale"):
            AppearanceConfig(distance_scale=bad)
    from pathlib import Path

    shipped = load_appearance(Path(__file__).parents[1] / "configs/default_model/appearance_far.yaml")
    assert shipped.distance_scale == (1.0, 2.2) and shipped.camera and shipped.object_colour


def test_rendering_at_another_size_scales_the_rectangles(single_manifest, tmp_path):
    small, large = tmp_path / "s", tmp_path / "l"
    render_dataset(single_manifest, small, RenderConfig(scenes=1))
    render_dataset(single_manifest, large, RenderConfig(scenes=1, image_size=192))
    from graspsam.data.jacquard import JacquardDataset

    a, b = JacquardDataset(small, split="all")[0], JacquardDataset(large, split="all")[0]
    assert b["image"].shape[:2] == (192, 192) and a["image"].shape[:2] == (96, 96)
    np.testing.assert_allclose(b["grasps"].center, 2 * a["grasps"].center, rtol=1e-4)


def test_render_of_scenes_the_manifest_lacks_is_refused(single_manifest, tmp_path):
    m = read_manifest(single_manifest)
    partial = tmp_path / "partial.jsonl.gz"
    write_manifest(partial, Manifest({**m.header, "scenes_requested": 5}, m.scenes[:2]))
    with pytest.raises(RenderError, match="lacks scenes \\[2\\]"):
        render_dataset(partial, tmp_path / "out", RenderConfig(scenes=3))
    with pytest.raises(RenderError, match="lacks scenes \\[2, 3, 4\\]"):  # a whole render of it, too
        render_dataset(partial, tmp_path / "out")
    summary = render_dataset(partial, tmp_path / "out", RenderConfig(scenes=2))
    assert summary["scenes"] == 2 and not summary["complete"]


def test_render_refuses_to_mix_with_other_files(single_manifest, tmp_path):
    """The loaders read every file they find: a render goes to an empty folder, the same render again,
    or replaces an earlier render with overwrite; any other folder is refused."""
    out = tmp_path / "out"
    render_dataset(single_manifest, out, RenderConfig(scenes=2))
    first = _tree(out)
    render_dataset(single_manifest, out, RenderConfig(scenes=2))  # the same render: the same files
    assert _tree(out) == first
    with pytest.raises(RenderError, match="another render"):
        render_dataset(single_manifest, out, RenderConfig(scenes=2, appearance=preset("randomized")))
    stale = out / "stale.txt"
    stale.write_text("left over")
    render_dataset(single_manifest, out, RenderConfig(scenes=1, appearance=preset("randomized")),
                   overwrite=True)
    assert not stale.exists() and len(read_split(out)) == 1
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    for overwrite in (False, True):
        with pytest.raises(RenderError, match="holds no render"):
            render_dataset(single_manifest, other, overwrite=overwrite)
    assert (other / "notes.txt").read_text() == "keep"


def read_split(root):
    files = [root / "splits" / name for name in ("seen.txt", "unseen.txt")]
    return [key for path in files for key in path.read_text().split()]


def test_shards_annotating_one_manifest_at_once_lose_nothing(single_manifest, tmp_path):
    """Two shards of one run writing the same manifest at the same time (a job array): every scene of
    both is in the file, the same records as one run's."""
    import subprocess
    import sys

    path = tmp_path / "shared.jsonl.gz"
    cmd = [sys.executable, "-m", "graspsam.apps.cli", "sim", "annotate", str(path), "--kind", "single",
           "--scenes", "3", "--seed", "5", "--split", "all", "--image-size", "96", "--candidates", "4",
           "--quiet"]
    procs = [subprocess.Popen([*cmd, "--shard", f"{i}/2"], stdout=subprocess.DEVNULL) for i in range(2)]
    assert [p.wait(timeout=300) for p in procs] == [0, 0]
    assert read_manifest(path).scenes == read_manifest(single_manifest).scenes


def test_extending_with_another_physics_version_is_refused(single_manifest, tmp_path):
    m = read_manifest(single_manifest)
    old = tmp_path / "old.jsonl.gz"
    write_manifest(old, Manifest({**m.header, "written_by": {"graspsam": "0.0.1", "bullet_api": "1"}},
                                 m.scenes[:2]))
    with pytest.raises(ManifestError, match="two physics versions"):
        annotate(old, GenerateConfig(scenes=3, **SINGLE))


# ------------------------------------------------------------------------------------------------ configs
def test_appearance_configs_load_and_bad_ones_are_named(tmp_path):
    assert load_appearance(None) is None and not AppearanceConfig().enabled
    assert preset("randomized").enabled
    path = tmp_path / "look.yaml"
    path.write_text("preset: randomized\nnoise_sigma: 2.0\nsaturation_range: [0.9, 1.0]\n")
    cfg = load_appearance(path)
    assert cfg.noise_sigma == 2.0 and cfg.saturation_range == (0.9, 1.0) and cfg.light
    assert dataclasses.asdict(load_appearance(cfg.to_dict())) == dataclasses.asdict(cfg)
    path.write_text("noise_sigmaa: 2.0\n")
    with pytest.raises(ValueError, match="noise_sigmaa"):
        load_appearance(path)
    with pytest.raises(ValueError, match="probability"):
        AppearanceConfig(blur_probability=2.0)
    with pytest.raises(ValueError, match="unknown appearance preset"):
        preset("fancy")
    with pytest.raises(FileNotFoundError, match="preset"):
        load_appearance(tmp_path / "missing.yaml")
    bad_configs = [(dict(gamma_range=(0.0, 1.0)), "gamma_range"), (dict(white_balance=1.0), "white_balance"),
                   (dict(fov_jitter_deg=50.0), "fov_jitter_deg"), (dict(noise_sigma=float("nan")), "finite"),
                   (dict(camera="no"), "true or false"), (dict(gain_range=(1, 2, 3)), "gain_range"),
                   (dict(depth_model={"step": 0}), "step"), (dict(depth_model={"noize": 1}), "noize"),
                   (dict(object_parts=(1, 3)), "object_parts"), (dict(object_parts=(2.5, 3)), "object_parts"),
                   (dict(object_parts_probability=-0.1), "probability")]
    for bad, message in bad_configs:
        with pytest.raises((ValueError, TypeError), match=message):
            AppearanceConfig(**bad)
    path.write_text("preset: randomized\ndepth_model: {noise: 0.003}\n")  # one key, the rest kept
    assert load_appearance(path).depth_model == {**preset("randomized").depth_model, "noise": 0.003}


def test_cli_annotate_then_render(tmp_path, capsys):
    manifest = tmp_path / "m.jsonl.gz"
    assert main(["sim", "annotate", str(manifest), "--kind", "single", "--scenes", "2", "--seed", "5",
                 "--split", "all", "--image-size", "64", "--candidates", "3", "--quiet"]) == 0
    assert "2 scenes (complete)" in capsys.readouterr().out
    out = tmp_path / "data"
    assert main(["sim", "render", str(manifest), "--out", str(out), "--appearance", "randomized",
                 "--seed", "1", "--quiet", "--json", str(tmp_path / "r.json")]) == 0
    summary = json.loads((tmp_path / "r.json").read_text())
    assert summary["scenes"] == 2 and summary["appearance"]["light"] is True
    assert (out / "splits" / "seen.txt").is_file()


def test_an_interrupted_annotation_keeps_what_it_finished(tmp_path):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) with parallel workers: the
    command ends promptly with 130 and the manifest holds every scene finished before it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    manifest = tmp_path / "m.jsonl.gz"
    cmd = [sys.executable, "-m", "graspsam.apps.cli", "sim", "annotate", str(manifest), "--kind", "single",
           "--scenes", "200", "--seed", "5", "--split", "all", "--image-size", "64", "--candidates", "2",
           "--workers", "2"]
    # A terminal's foreground job has Ctrl-C at its default action; a test run started in the
    # background by a non-interactive shell inherits it ignored, so the command is given the default.
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                            start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    finished = 0
    deadline = time.monotonic() + 120
    while finished < 3 and time.monotonic() < deadline:
        line = proc.stderr.readline()
        finished += line.startswith("[")
    assert finished >= 3
    os.killpg(proc.pid, signal.SIGINT)
    try:
        assert proc.wait(timeout=30) == 130
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    m = read_manifest(manifest)
    assert len(m.scenes) >= 3 and not m.complete


def test_the_appearance_picture_script_takes_a_look_and_overrides(single_manifest, tmp_path):
    import importlib.util

    from PIL import Image

    script = Path(__file__).resolve().parents[1] / "scripts" / "appearance_examples.py"
    spec = importlib.util.spec_from_file_location("appearance_examples", script)
    examples = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(examples)
    out = tmp_path / "parts.png"
    args = [str(single_manifest), "--out", str(out), "--seeds", "1", "--size", "48"]
    assert examples.main([*args, "--set", "object_parts_probability=1", "--set", "object_parts=[3, 3]"]) == 0
    assert Image.open(out).size == (96, 48)  # the plain render and one look
    with pytest.raises(SystemExit):  # not KEY=VALUE: a usage error
        examples.main([*args, "--set", "object_parts_probability"])
    with pytest.raises(ValueError, match="object_partz"):
        examples.main([*args, "--set", "object_partz=1"])
