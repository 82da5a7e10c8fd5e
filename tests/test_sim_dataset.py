"""Generated datasets: exact file formats, loader round trip, determinism, resuming and sharding."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

pytest.importorskip("pybullet")

from graspsam.sim.annotate import AnnotationConfig, annotate_scene
from graspsam.sim.generate import GenerateConfig, finished, generate, marker_path, parse_shard
from graspsam.sim.gripper import Gripper
from graspsam.sim.objects import random_urdf
from graspsam.sim.scenes import SceneConfig, build_scene
from graspsam.sim.world import World

pytestmark = pytest.mark.sim

SMALL = dict(image_size=128, candidates_per_object=6)


def _tree(root):
    """{relative path: bytes} of every dataset file (the bookkeeping folder excluded)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and ".graspsam_sim" not in p.parts}


@pytest.fixture(scope="module")
def single_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("jacquard")
    summary = generate(root, GenerateConfig(kind="single", scenes=2, seed=5, split="all", **SMALL))
    return root, summary


@pytest.fixture(scope="module")
def clutter_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("grasp_anything")
    summary = generate(root, GenerateConfig(kind="clutter", scenes=1, seed=1, min_objects=3, max_objects=3,
                                            candidates_per_object=4, image_size=128))
    return root, summary


def test_same_seed_same_scene_and_annotations():
    cfg = SceneConfig(kind="clutter", image_size=96, min_objects=2, max_objects=2)
    objects = [random_urdf(3), random_urdf(10)]
    results = []
    with World() as world:
        for seed in (4, 4, 5):
            scene = build_scene(world, objects, cfg, seed)
            ann = annotate_scene(scene, Gripper(world), np.random.default_rng(seed),
                                 AnnotationConfig(candidates_per_object=3))
            results.append((scene.rgb.copy(), scene.depth.copy(), scene.rendering.segmentation.copy(),
                            [(a.positives.center.copy(), a.positives.angle.copy(), a.trials) for a in ann]))
    (rgb0, d0, s0, a0), (rgb1, d1, s1, a1), (rgb2, *_ ) = results
    np.testing.assert_array_equal(rgb0, rgb1)
    np.testing.assert_array_equal(d0, d1)
    np.testing.assert_array_equal(s0, s1)
    for (c0, t0, n0), (c1, t1, n1) in zip(a0, a1):
        np.testing.assert_array_equal(c0, c1)
        np.testing.assert_array_equal(t0, t1)
        assert n0 == n1
    assert not np.array_equal(rgb0, rgb2)  # the seed matters


def test_jacquard_files_are_exact(single_root):
    import tifffile
    from PIL import Image

    root, summary = single_root
    assert summary["scenes_done"] == 2 and summary["samples"] >= 1
    grasp_files = sorted(root.glob("*/*_grasps.txt"))
    assert len(grasp_files) == summary["samples"]
    g = grasp_files[0]
    stem = g.name[: -len("_grasps.txt")]
    view, obj = stem.split("_", 1)
    assert view.isdigit() and g.parent.name == obj
    raw = g.read_bytes()
    assert raw.endswith(b"\r\n") and raw.count(b"\r\n") == raw.count(b"\n")
    for line in raw.decode().splitlines():
        x, y, theta, w, h = (float(v) for v in line.split(";"))
        assert 0 <= x < 128 and 0 <= y < 128 and -90 <= theta <= 90 and w > 0 and h > 0
    rgb = Image.open(g.parent / f"{stem}_RGB.png")
    mask = Image.open(g.parent / f"{stem}_mask.png")
    assert rgb.mode == "RGB" and rgb.size == (128, 128) and mask.mode == "L"
    assert set(np.unique(np.asarray(mask)).tolist()) <= {0, 255}
    for kind in ("perfect", "stereo"):
        with tifffile.TiffFile(g.parent / f"{stem}_{kind}_depth.tiff") as tif:
            page = tif.pages[0]
            depth = page.asarray()
            assert depth.dtype == np.float32 and depth.shape == (128, 128)
            assert page.compression == 5  # LZW, as the real files
        if kind == "perfect":
            assert np.isfinite(depth).all() and 0.3 < depth.min() and depth.max() < 0.7
        else:
            assert (depth == -1.0).any() and ((depth == -1.0) | (depth > 0.3)).all()
    split_keys = (root / "splits" / "seen.txt").read_text().split() + \
        (root / "splits" / "unseen.txt").read_text().split()
    assert sorted(split_keys) == sorted(p.name[: -len("_grasps.txt")] for p in grasp_files)


def test_jacquard_round_trip_through_the_loader(single_root):
    from graspsam.data import build_dataset

    root, summary = single_root
    ds = build_dataset("jacquard", root, split="all", depth="perfect")
    assert len(ds) == summary["samples"]
    sample = ds[0]
    key = sample["key"]
    _view, obj = key.split("_", 1)
    lines = (root / obj / f"{key}_grasps.txt").read_text().splitlines()
    assert len(sample["grasps"]) == len(lines)
    x, y, theta, w, _h = (float(v) for v in lines[0].split(";"))
    np.testing.assert_allclose(sample["grasps"].center[0], [x, y], atol=1e-4)
    assert sample["grasps"].width[0] == pytest.approx(w, abs=1e-3)
    assert np.degrees(sample["grasps"].angle[0]) == pytest.approx(-theta, abs=1e-3)
    meta = json.loads((root / obj / f"{key}_camera.json").read_text())
    assert sample["split"] == meta["objects"][0]["split"]
    # Every positive rectangle's centre lies on (or right next to) the object mask.
    m = sample["mask"]
    cols = np.clip(sample["grasps"].center[:, 0].astype(int), 0, 127)
    rows = np.clip(sample["grasps"].center[:, 1].astype(int), 0, 127)
    near = np.array([m[max(r - 2, 0): r + 3, max(c - 2, 0): c + 3].any() for r, c in zip(rows, cols)])
    assert near.mean() > 0.9
    assert sample["depth"].dtype == np.float32 and np.isfinite(sample["depth"]).all()
    np.testing.assert_allclose(sample["intrinsics"], meta["camera"]["intrinsics"])


def test_grasp_anything_files_and_loader(clutter_root):
    import torch

    from graspsam.data import build_dataset

    root, summary = clutter_root
    labels = sorted((root / "grasp_label_positive").glob("*.pt"))
    assert len(labels) == summary["samples"] >= 1
    sha, k = labels[0].stem.rsplit("_", 1)
    assert len(sha) == 64 and int(k) >= 0
    t = torch.load(labels[0], weights_only=True)
    assert t.dtype == torch.float32 and t.ndim == 2 and t.shape[1] == 6
    assert (t[:, 0] > 0).all() and (t[:, 5] >= 0).all() and (t[:, 5] < 180).all()
    mask = np.load(root / "mask" / f"{labels[0].stem}.npy", allow_pickle=False)
    assert mask.dtype == np.uint8 and mask.shape == (128, 128) and set(np.unique(mask)) <= {0, 1}
    with open(root / "scene_description" / f"{sha}.pkl", "rb") as fh:
        text, names = pickle.load(fh)
    assert isinstance(text, str) and all(isinstance(n, str) for n in names) and int(k) < len(names)
    ds = build_dataset("grasp-anything", root, split="all")
    assert len(ds) == summary["samples"]
    item = next(ds[i] for i in range(len(ds)) if ds[i]["key"] == labels[0].stem)
    assert item["text"] == names[int(k)] and item["image"].shape == (128, 128, 3)
    np.testing.assert_array_equal(item["mask"], mask > 0)
    np.testing.assert_allclose(item["grasps"].center, t[:, 1:3].numpy(), atol=1e-4)
    np.testing.assert_allclose(np.degrees(item["grasps"].angle) % 180, (-t[:, 5].numpy()) % 180, atol=1e-3)
    camera = json.loads((root / "camera" / f"{sha}.json").read_text())["camera"]
    np.testing.assert_allclose(item["intrinsics"], camera["intrinsics"])
    assert item["depth"] is None  # RGB only unless asked, as the real dataset
    with_depth = build_dataset("grasp-anything", root, split="all", depth="perfect")[0]
    assert with_depth["depth"].shape == (128, 128) and np.nanmax(with_depth["depth"]) < 3.0


def test_sim_camera_and_depth_files_are_checked(clutter_root, tmp_path):
    import shutil

    from graspsam.data import build_dataset
    from graspsam.data.errors import DatasetError

    root, _ = clutter_root
    copy = tmp_path / "ga"
    shutil.copytree(root, copy)
    sha = sorted((copy / "camera").glob("*.json"))[0].stem
    (copy / "camera" / f"{sha}.json").write_text('{"camera": {"intrinsics": [[0, 0, 64], [0, 300, 64]]}}')
    records = build_dataset("grasp-anything", copy).records
    sample = next(i for i, r in enumerate(records) if r.key.startswith(sha))
    with pytest.raises(DatasetError, match="3 x 3 matrix"):
        build_dataset("grasp-anything", copy)[sample]
    (copy / "camera" / f"{sha}.json").write_text("not json")
    with pytest.raises(DatasetError, match="no camera intrinsics"):
        build_dataset("grasp-anything", copy)[sample]
    (copy / "camera" / f"{sha}.json").unlink()  # no camera file: no intrinsics, as in the real dataset
    assert build_dataset("grasp-anything", copy)[sample]["intrinsics"] is None
    (copy / "depth" / f"{sha}.tiff").unlink()
    with pytest.raises(DatasetError, match="Grasp-Anything has no depth"):
        build_dataset("grasp-anything", copy, depth="perfect")[sample]


def test_eval_reranks_with_the_datasets_depth_and_camera(single_root, tmp_path, capsys):
    from graspsam.apps.cli import main

    root, summary = single_root
    base = ["eval", "--model", "oracle", "--data", f"jacquard:{root}", "--splits", "all", "--quiet"]
    out = tmp_path / "r.json"
    assert main([*base, "--depth", "perfect", "--rerank", "--json", str(out)]) == 0
    row = json.loads(out.read_text())["results"][0]
    assert row["samples"] == {"all": summary["samples"]} and 0.0 <= row["rates"]["all"]["1"] <= 1.0
    assert main([*base, "--rerank"]) == 2
    assert "--rerank needs --depth" in capsys.readouterr().err


def test_resume_after_a_crash_gives_the_same_dataset(single_root, tmp_path):
    root, _ = single_root
    config = GenerateConfig(kind="single", scenes=2, seed=5, split="all", **SMALL)
    # Simulate a crash in scene 1: its marker never got written and one of its files is truncated.
    copy = tmp_path / "copy"
    generate(copy, GenerateConfig(kind="single", scenes=1, seed=5, split="all", **SMALL))
    reference = _tree(root)
    partial = next(k for k in reference if k.endswith("_RGB.png") and k not in _tree(copy))
    (copy / partial).parent.mkdir(parents=True, exist_ok=True)
    (copy / partial).write_bytes(reference[partial][:10])
    summary = generate(copy, config)
    assert summary["scenes_this_run"] == 1 and summary["scenes_done"] == 2
    assert _tree(copy) == reference  # same bytes, nothing duplicated, nothing lost
    again = generate(copy, config)
    assert again["scenes_this_run"] == 0


def test_shards_partition_the_run(single_root, tmp_path):
    root, _ = single_root
    out = tmp_path / "sharded"
    for i in (0, 1):
        generate(out, GenerateConfig(kind="single", scenes=2, seed=5, split="all", shard=(i, 2), **SMALL))
    assert sorted(finished(out)) == [0, 1]
    assert _tree(out) == _tree(root)
    assert marker_path(out, 1).is_file()


def test_parallel_workers_give_the_same_files(single_root, tmp_path):
    root, _ = single_root
    out = tmp_path / "parallel"
    summary = generate(out, GenerateConfig(kind="single", scenes=2, seed=5, split="all", workers=2, **SMALL))
    assert summary["scenes_this_run"] == 2
    assert _tree(out) == _tree(root)


def test_bad_settings_are_refused(single_root):
    root, _ = single_root
    with pytest.raises(ValueError, match="other settings"):
        generate(root, GenerateConfig(kind="single", scenes=2, seed=6, split="all", **SMALL))
    with pytest.raises(ValueError, match="i/N"):
        parse_shard("3")
    with pytest.raises(ValueError, match="0 <= i < N"):
        parse_shard("2/2")
    with pytest.raises(ValueError, match="kind"):
        GenerateConfig(kind="pile")
