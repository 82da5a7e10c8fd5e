"""``graspsam info``: backbones and parameter counts, as text and JSON."""

from __future__ import annotations

import json

from graspsam.apps.cli import main

EXPECTED_TOTALS = {
    "mobile_sam": 10_130_092,
    "efficient_sam_vitt": 10_223_204,
    "efficient_sam_vits": 26_413_028,
}


def test_info_json_file(tmp_path, capsys):
    out = tmp_path / "info.json"
    assert main(["info", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    rows = {b["name"]: b for b in report["backbones"]}
    for name, total in EXPECTED_TOTALS.items():
        p = rows[name]["params"]
        assert p["total"] == total
        assert p["image_encoder"] + p["prompt_encoder"] + p["mask_decoder"] == p["total"]
    assert rows["mobile_sam"]["params_unused"] == 321_640
    assert rows["mobile_sam"]["params_in_use"] == 9_808_452
    assert rows["efficient_sam_vits"]["checkpoint"]["file"] == "efficient_sam_vits.pt.zip"
    assert rows["mobile_sam_tiny"]["checkpoint"] is None
    text = capsys.readouterr().out
    assert "10,130,092" in text and "26,413,028" in text and "9,808,452 in use" in text


def test_info_json_stdout_is_pure_json(capsys, monkeypatch):
    import graspsam.modeling.backbones as backbones

    # One small backbone keeps this test fast; the full list is covered above.
    monkeypatch.setattr(backbones, "list_backbones", lambda: ["mobile_sam_tiny"])
    assert main(["info", "--json", "-"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["version"]
    assert [b["name"] for b in report["backbones"]] == ["mobile_sam_tiny"]
    p = report["backbones"][0]["params"]
    assert p["total"] == p["image_encoder"] + p["prompt_encoder"] + p["mask_decoder"] > 0
