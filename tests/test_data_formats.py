"""Each loader on small synthetic folders written in the exact distributed format, and bad input."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest
import tifffile
import torch
from PIL import Image

from graspsam.data import DatasetError, build_dataset
from graspsam.data.check import check_dataset
from graspsam.data.io import load_plain_pickle

SHA = "ab" * 32  # a 64-hex image id, as Grasp-Anything uses


def _png(path, arr):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr).save(path)


def write_jacquard(root, obj="1a2b3c", view=0, size=64, lines=None, final_newline=False):
    d = root / "Jacquard_Dataset_0" / obj
    stem = f"{view}_{obj}"
    rgb = np.zeros((size, size, 3), np.uint8)
    rgb[..., 0] = 200
    _png(d / f"{stem}_RGB.png", rgb)
    mask = np.zeros((size, size), np.uint8)
    mask[16:48, 20:44] = 255
    _png(d / f"{stem}_mask.png", mask)
    lines = lines or ["32.0;30.5;90.0;20.0;6.0", "32.0;30.5;90.0;20.0;12.0", "30;32;-45.5;18.25;5"]
    body = "\r\n".join(lines) + ("\r\n" if final_newline else "")
    (d / f"{stem}_grasps.txt").write_bytes(body.encode())
    depth = np.full((size, size), 1.5, np.float32)
    tifffile.imwrite(d / f"{stem}_perfect_depth.tiff", depth, compression="lzw")
    stereo = depth.copy()
    stereo[:4, :8] = -1.0
    tifffile.imwrite(d / f"{stem}_stereo_depth.tiff", stereo, compression="lzw")
    return d, stem


def test_jacquard_layout_crlf_without_final_newline(tmp_path):
    write_jacquard(tmp_path)
    ds = build_dataset("jacquard", tmp_path, depth="stereo")
    s = ds[0]
    g = s["grasps"]
    assert len(g) == 3  # the last line has no line end and is still read whole
    np.testing.assert_allclose(g.center[2], [30, 32])
    assert np.isclose(np.degrees(g.angle[2]), 45.5) and np.isclose(g.width[2], 18.25)
    assert np.isnan(s["depth"]).sum() == 32 and s["split"] is None and s["key"] == "0_1a2b3c"
    assert s["mask"].sum() == 32 * 24


def test_jacquard_nan_lines_are_skipped_and_bad_lines_name_the_file(tmp_path):
    write_jacquard(tmp_path, lines=["10;10;0;8;2", "nan;10;0;8;2", "10;10;0;0;2"])
    s = build_dataset("jacquard", tmp_path)[0]
    assert len(s["grasps"]) == 1
    assert s["meta"]["skip_reasons"] == {"non-finite value": 1, "non-positive opening": 1}
    _, stem = write_jacquard(tmp_path / "bad", lines=["10;10;0;8"])
    with pytest.raises(DatasetError, match=rf"{stem}_grasps.txt, line 1"):
        build_dataset("jacquard", tmp_path / "bad")[0]


def test_missing_and_corrupt_files_name_the_file(tmp_path):
    d, stem = write_jacquard(tmp_path)
    os.remove(d / f"{stem}_mask.png")
    with pytest.raises(DatasetError, match=f"missing file .*{stem}_mask.png"):
        build_dataset("jacquard", tmp_path)[0]
    d, stem = write_jacquard(tmp_path / "c")
    (d / f"{stem}_RGB.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    with pytest.raises(DatasetError, match=f"{stem}_RGB.png"):
        build_dataset("jacquard", tmp_path / "c")[0]
    report = check_dataset("jacquard", tmp_path / "c")
    assert report["summary"]["errors"] == 1 and report["samples"][0]["error_file"].endswith("_RGB.png")
    d, stem = write_jacquard(tmp_path / "t")
    (d / f"{stem}_perfect_depth.tiff").write_bytes(b"II*\x00garbage")
    with pytest.raises(DatasetError, match=f"{stem}_perfect_depth.tiff"):
        build_dataset("jacquard", tmp_path / "t", depth="perfect")[0]


def test_empty_folder_explains_the_layout(tmp_path):
    with pytest.raises(DatasetError, match=r"Expected layout:(.|\n)*_grasps\.txt"):
        build_dataset("jacquard", tmp_path)
    with pytest.raises(DatasetError, match="does not exist"):
        build_dataset("cornell", tmp_path / "nope")
    with pytest.raises(ValueError, match="unknown dataset format"):
        build_dataset("coco", tmp_path)


def write_grasp_anything(root, objects=(0, 1, 10), with_scene=True):
    _png(root / "image" / f"{SHA}.jpg", np.full((416, 416, 3), 90, np.uint8))
    for k in objects:
        rows = torch.tensor(
            [
                [0.012, 200.0 + k, 150.0, 60.0, 20.0, 155.9],
                [0.011, 100.0, 120.0, 30.0, 8.0, 26.8],
                [0.013, float("nan"), 1.0, 1.0, 1.0, 0.0],
            ]
        )
        (root / "grasp_label_positive").mkdir(parents=True, exist_ok=True)
        torch.save(rows, root / "grasp_label_positive" / f"{SHA}_{k}.pt")
        mask = np.zeros((416, 416), np.uint8)
        mask[100:200, 80:260] = 1
        (root / "mask").mkdir(exist_ok=True)
        np.save(root / "mask" / f"{SHA}_{k}.npy", mask)
    if with_scene:
        (root / "scene_description").mkdir(exist_ok=True)
        names = [f"object {i}" for i in range(12)]
        with open(root / "scene_description" / f"{SHA}.pkl", "wb") as f:
            pickle.dump(("a table with things", names), f)


def test_grasp_anything_layout_multi_digit_index_and_names(tmp_path):
    write_grasp_anything(tmp_path)
    ds = build_dataset("grasp-anything", tmp_path)
    assert [r.id for r in ds.records] == [f"{SHA}_0", f"{SHA}_1", f"{SHA}_10"]
    s = ds[2]
    assert s["text"] == "object 10" and s["image"].shape == (416, 416, 3) and s["depth"] is None
    assert len(s["grasps"]) == 2 and s["meta"]["skip_reasons"] == {"non-finite value": 1}
    np.testing.assert_allclose(s["grasps"].center[0], [210, 150], atol=1e-4)
    assert np.isclose(np.degrees(s["grasps"].angle[0]), -155.9 + 180, atol=1e-4)


def test_grasp_anything_split_with_user_lists_sorted_naturally(tmp_path):
    write_grasp_anything(tmp_path, objects=range(12))
    (tmp_path / "splits").mkdir()
    seen = [f"{SHA}_{k}" for k in range(11)]
    (tmp_path / "splits" / "seen.txt").write_text("\n".join(reversed(seen)) + "\n")
    (tmp_path / "splits" / "unseen.txt").write_text(f"{SHA}_11\n")
    base = build_dataset("grasp-anything", tmp_path, split="base")
    trainval = build_dataset("grasp-anything", tmp_path, split="trainval")
    # floor(0.9 * 11) = 9 training keys in natural order (_9 before _10), the rest is the test split.
    assert [r.key for r in trainval.records] == seen[:9]
    assert [r.key for r in base.records] == seen[9:]
    val = build_dataset("grasp-anything", tmp_path, split="val")
    train = build_dataset("grasp-anything", tmp_path, split="train")
    assert {r.key for r in val.records} | {r.key for r in train.records} == set(seen[:9])
    assert not {r.key for r in val.records} & {r.key for r in train.records}
    new = build_dataset("grasp-anything", tmp_path, split="new")
    assert [r.key for r in new.records] == [f"{SHA}_11"] and new[0]["split"] == "new"


def test_scene_description_pickle_is_never_executed(tmp_path):
    write_grasp_anything(tmp_path, objects=(0,), with_scene=False)
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    (tmp_path / "scene_description").mkdir()
    with open(tmp_path / "scene_description" / f"{SHA}.pkl", "wb") as f:
        pickle.dump(Evil(), f)
    with pytest.raises(DatasetError, match=r"plain-data pickle.*refusing"):
        build_dataset("grasp-anything", tmp_path)[0]
    assert not marker.exists()
    with pytest.raises(DatasetError, match="refusing"):
        load_plain_pickle(tmp_path / "scene_description" / f"{SHA}.pkl")


def test_grasp_anything_pp_parts_and_instructions(tmp_path):
    write_grasp_anything(tmp_path / "ga", objects=(3,))
    pp = tmp_path / "pp"
    (pp / "grasp_label_positive").mkdir(parents=True)
    (pp / "part_mask").mkdir()
    (pp / "grasp_instructions").mkdir()
    for part in (0, 1):
        stem = f"{SHA}_3_{part}"
        torch.save(
            torch.tensor([[0.01, 50.0, 60.0, 20.0, 6.0, 10.0]]), pp / "grasp_label_positive" / f"{stem}.pt"
        )
        m = np.zeros((416, 416), np.uint8)
        m[40:80, 30:70] = 1
        np.save(pp / "part_mask" / f"{stem}.npy", m)
        with open(pp / "grasp_instructions" / f"{stem}.pkl", "wb") as f:
            pickle.dump(f"Grasp the handle {part} of the mug", f)
    ds = build_dataset("grasp-anything-pp", pp, image_dir=tmp_path / "ga" / "image")
    assert [r.id for r in ds.records] == [f"{SHA}_3_0", f"{SHA}_3_1"]
    s = ds[1]
    assert s["key"] == f"{SHA}_3" and s["text"] == "Grasp the handle 1 of the mug"
    assert s["mask"].sum() == 1600 and len(s["grasps"]) == 1
    with pytest.raises(DatasetError, match=r"missing file .*\.jpg"):
        build_dataset("grasp-anything-pp", pp)[0]  # images default to ROOT/image


def test_cornell_layout_with_nan_rectangle(tmp_path):
    d = tmp_path / "01"
    _png(d / "pcd0100r.png", np.zeros((48, 64, 3), np.uint8))
    rect = ["10 20 ", "30 20 ", "30 28 ", "10 28"]
    nan = ["NaN NaN ", "5 5 ", "6 6 ", "NaN NaN"]
    (d / "pcd0100cpos.txt").write_bytes(("\r\n".join(rect + nan + rect) + "\r\n").encode())
    tifffile.imwrite(d / "pcd0100d.tiff", np.full((48, 64), 0.7, np.float32))
    s = build_dataset("cornell", tmp_path, depth="tiff")[0]
    assert len(s["grasps"]) == 2 and s["meta"]["skip_reasons"] == {"NaN vertex": 1}
    np.testing.assert_allclose(s["grasps"].center[0], [20, 24])
    assert np.isclose(s["grasps"].width[0], 20) and np.isclose(s["grasps"].jaw[0], 8)
    assert s["mask"].sum() == 21 * 9  # the union of the rectangles, boundary included (no masks)
    (d / "pcd0100cpos.txt").write_text("1 2\n3 4\n5 6\n")
    with pytest.raises(DatasetError, match=r"pcd0100cpos\.txt: 3 vertices"):
        build_dataset("cornell", tmp_path)[0]
    with pytest.raises(DatasetError, match="no Base/New lists"):
        build_dataset("cornell", tmp_path, split="base")


def test_ocid_layout_per_class_masks_and_split_files(tmp_path):
    seq = tmp_path / "ARID20" / "table" / "top" / "mixed" / "seq01"
    name = "result_2018-08-20-11-19-06"
    _png(seq / "rgb" / f"{name}.png", np.zeros((48, 64, 3), np.uint8))
    seg = np.zeros((48, 64), np.uint8)
    seg[10:20, 10:30] = 3
    seg[30:40, 40:60] = 7
    _png(seq / "seg_mask_labeled_combi" / f"{name}.png", seg)
    depth = np.full((48, 64), 800, np.uint16)
    depth[0, :10] = 0
    _png(seq / "depth" / f"{name}.png", depth)
    for cls, rect in ((3, "12 15\n28 15\n28 18\n12 18\n"), (7, "42 35\n58 35\n58 38\n42 38\n")):
        p = seq / "Annotations_per_class" / name / str(cls) / f"{name}.txt"
        p.parent.mkdir(parents=True)
        p.write_text(rect)
    (tmp_path / "data_split").mkdir()
    (tmp_path / "data_split" / "training_0.txt").write_text(f"ARID20/table/top/mixed/seq01,{name}.png\n")
    (tmp_path / "data_split" / "validation_0.txt").write_text("ARID20/other/seq02,x.png\n")
    ds = build_dataset("ocid", tmp_path, split="train", depth="png")
    assert len(ds) == 2 and ds[0]["meta"]["class_id"] == 3
    s = ds[1]
    assert s["mask"].sum() == 200 and np.isclose(s["grasps"].center[0], [50, 36.5]).all()
    assert np.isnan(s["depth"]).sum() == 10 and np.isclose(np.nanmax(s["depth"]), 0.8)
    assert len(build_dataset("ocid", tmp_path, split="val")) == 0


def test_data_check_json_to_stdout_and_exit_codes(tmp_path, capsys):
    import json

    from graspsam.apps.cli import main

    write_grasp_anything(tmp_path, objects=(0, 1))
    (tmp_path / "mask" / f"{SHA}_1.npy").write_bytes(b"not an npy file")
    assert main(["data", "check", str(tmp_path), "--format", "grasp-anything", "--json", "-"]) == 1
    out = capsys.readouterr()
    report = json.loads(out.out)  # the JSON alone on stdout; the human lines go to stderr
    ok, bad = report["samples"]
    assert ok["grasps"] == 2 and ok["skipped"] == 1 and ok["skip_reasons"] == {"non-finite value": 1}
    assert ok["mask_area"] == 100 * 180 and ok["image_size"] == [416, 416] and ok["text"] == "object 0"
    assert not bad["ok"] and bad["error_file"].endswith(f"{SHA}_1.npy")
    assert report["summary"]["errors"] == 1 and report["summary"]["split_counts"]["unlisted"] == 2
    assert f"ERROR {SHA}_1" in out.err
    assert main(["data", "check", str(tmp_path / "missing"), "--format", "cornell"]) == 2


def test_absurd_grasps_are_counted_invalid_without_huge_allocations(tmp_path):
    import tracemalloc

    d = tmp_path / "cornell" / "01"
    _png(d / "pcd0100r.png", np.zeros((48, 64, 3), np.uint8))
    rect = ["10 20", "30 20", "30 28", "10 28"]
    far = ["-1e10 20", "30 20", "30 28", "-1e10 28"]  # rasterised, a 1e10-pixel-wide rectangle
    wide = ["-1e6 -1e6", "1e6 -1e6", "1e6 1e6", "-1e6 1e6"]  # centred in the image, 2e6 px wide
    (d / "pcd0100cpos.txt").write_text("\n".join(rect + far + wide) + "\n")
    write_jacquard(tmp_path / "jacquard", lines=["32;30;0;20;6", "-1e10;30;0;20;6", "32;30;0;1e9;6",
                                                 "32;30;0;20;1e9", "32;1e300;0;20;6"])
    tracemalloc.start()
    try:
        cornell = check_dataset("cornell", tmp_path / "cornell")
        jacquard = check_dataset("jacquard", tmp_path / "jacquard")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50e6  # a few small images, not gigabytes of mask
    (c,) = cornell["samples"]
    assert c["ok"] and c["grasps"] == 1 and c["mask_area"] == 21 * 9
    assert c["skip_reasons"] == {"centre outside the image": 1, "opening or jaw larger than the image": 1}
    (j,) = jacquard["samples"]
    assert j["ok"] and j["grasps"] == 1
    assert j["skip_reasons"] == {"centre outside the image": 2, "opening or jaw larger than the image": 2}
    assert jacquard["summary"]["skipped"] == 4
