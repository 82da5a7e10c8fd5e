"""The loaders on unmodified Jacquard and Cornell files (skipped when ../shared is absent)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tifffile

from graspsam.apps.cli import main
from graspsam.data import build_dataset
from graspsam.data.check import check_dataset


@pytest.fixture(scope="module")
def jacquard_root(reference_dir):
    return reference_dir / "real_samples" / "jacquard"


@pytest.fixture(scope="module")
def cornell_root(reference_dir):
    return reference_dir / "real_samples" / "cornell"


def test_every_jacquard_line_is_parsed_with_the_right_geometry(jacquard_root):
    ds = build_dataset("jacquard", jacquard_root)
    assert len(ds) == 4
    for rec in ds.records:
        lines = [ln for ln in rec.files["grasps"].read_bytes().decode().split("\r\n") if ln]
        s = ds[ds.records.index(rec)]
        assert len(s["grasps"]) == len(lines) and s["meta"]["skipped"] == 0
        x, y, theta, w, h = (float(v) for v in lines[0].split(";"))
        g = s["grasps"][0]
        np.testing.assert_allclose(g.center[0], [x, y])
        np.testing.assert_allclose(g.angle[0], -np.radians(theta))
        np.testing.assert_allclose([g.width[0], g.jaw[0]], [w, h])
        assert s["image"].shape == (1024, 1024, 3) and s["image"].dtype == np.uint8
        assert s["mask"].dtype == bool and 0 < s["mask"].sum() < 1024 * 1024
        # Grasp centres lie on the object's mask (x = column); swapping x and y would miss it.
        cx, cy = np.round(s["grasps"].center).astype(int).T
        assert s["mask"][cy, cx].mean() > 0.8 and s["mask"][cx, cy].mean() < 0.3


def test_first_jacquard_file_known_values(jacquard_root):
    ds = build_dataset("jacquard", jacquard_root)
    s = ds[0]
    assert s["id"] == "0_1a9fa4c269cfcc1b738e43095496b061" and s["split"] == "base"
    g = s["grasps"]
    assert len(g) == 127
    # Line 1: 470.14815;253.89551;68.2615;25.5;25.6211 -> 68.26 deg clockwise on screen.
    assert np.isclose(np.degrees(g.angle[0]), -68.2615)
    c = g.corners[0]
    assert np.isclose(np.linalg.norm(c[1] - c[0]), 25.5) and np.isclose(np.linalg.norm(c[2] - c[1]), 25.6211)


def test_stereo_depth_invalid_pixels_become_nan(jacquard_root):
    ds = build_dataset("jacquard", jacquard_root, depth="stereo")
    s = ds[0]
    raw = tifffile.imread(ds.records[0].files["stereo_depth"])
    assert (raw == -1).sum() > 0
    assert np.isnan(s["depth"]).sum() == (raw == -1).sum()
    valid = ~np.isnan(s["depth"])
    np.testing.assert_array_equal(s["depth"][valid], raw[valid])
    perfect = build_dataset("jacquard", jacquard_root, depth="perfect")[0]["depth"]
    assert perfect.dtype == np.float32 and np.isfinite(perfect).all() and 1.0 < perfect.mean() < 2.0


def test_jacquard_splits_pick_listed_views_only(jacquard_root):
    trainval = build_dataset("jacquard", jacquard_root, split="trainval")
    new = build_dataset("jacquard", jacquard_root, split="new")
    assert len(new) == 0  # none of the sample views is in the New list
    base_side = {r.key for r in trainval.records} | {
        r.key for r in build_dataset("jacquard", jacquard_root, split="base").records
    }
    assert base_side == {"0_1a9fa4c269cfcc1b738e43095496b061", "1_1a9fa4c269cfcc1b738e43095496b061"}


def test_cornell_nan_rectangle_is_skipped_and_counted(cornell_root):
    ds = build_dataset("cornell", cornell_root, depth="tiff")
    by_id = {ds[i]["id"]: ds[i] for i in range(len(ds))}
    assert sorted(by_id) == ["pcd0100", "pcd0101", "pcd0165"]
    s = by_id["pcd0165"]
    assert len(s["grasps"]) == 2 and s["meta"]["skip_reasons"] == {"NaN vertex": 1}
    # First rectangle: (310, 269.716) (313, 301) (341, 298) (338, 266.716).
    g = s["grasps"][0]
    np.testing.assert_allclose(g.center[0], [325.5, 283.858])
    assert np.isclose(g.width[0], np.hypot(3, 31.284)) and np.isclose(g.jaw[0], np.hypot(28, 3))
    assert np.isclose(g.angle[0], np.arctan2(-31.284, 3))
    assert len(by_id["pcd0100"]["grasps"]) == 4 and by_id["pcd0100"]["meta"]["skipped"] == 0
    assert s["image"].shape == (480, 640, 3) and s["depth"].shape == (480, 640)
    assert s["meta"]["mask_source"] == "grasp_rectangles" and s["mask"].any()


def test_data_check_reports_real_folders(jacquard_root, cornell_root, tmp_path, capsys):
    rep = check_dataset("cornell", cornell_root)
    assert rep["summary"]["skipped"] == 1 and rep["summary"]["errors"] == 0
    assert rep["summary"]["grasps"] == 10
    out = tmp_path / "check.json"
    assert main(["data", "check", str(jacquard_root), "--format", "jacquard", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["summary"]["grasps"] == 127 + 139 + 166 + 132
    first = data["samples"][0]
    assert first["grasps"] == 127 and first["skipped"] == 0 and first["mask_area"] > 0
    assert first["image_size"] == [1024, 1024]
    assert first["valid_depth"]["perfect"] == 1.0 and 0.98 < first["valid_depth"]["stereo"] < 1.0
    assert "split lists: 2 base, 0 new, 2 unlisted" in capsys.readouterr().out


def test_targets_from_real_grasps_decode_to_a_successful_grasp(jacquard_root):
    from graspsam.data import GraspSampleTransform, PromptSampler
    from graspsam.evaluation.metric import evaluate_sample
    from graspsam.structures.grasp_maps import decode_grasp_maps

    ds = build_dataset("jacquard", jacquard_root)
    t = GraspSampleTransform(512, prompt=PromptSampler("box"))
    for i in (0, 3):
        out = t(ds[i], i)
        # Distances of the 1024-px recipe at 512 px / stride 4 = 128-px maps: divide by 8.
        (pred,) = decode_grasp_maps(
            out["quality"],
            out["angle_cos"],
            out["angle_sin"],
            out["width"],
            width_scale=t.width_scale,
            stride=4,
            sigma_quality=0.25,
            sigma_angle=0.25,
            sigma_width=0.125,
            min_distance=3,
            top_k=3,
        )
        res = evaluate_sample(pred.sorted(), out["grasps"], top_k=(1, 3))
        assert res.success[1], (i, res)
