"""``graspsam weights``: listing, verified downloads into the cache, paths, and the offline errors.

Downloads come from ``file://`` URLs of files the tests write (the real fetch code, no network)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import pytest

from graspsam.apps.cli import main
from graspsam.modeling import backbones


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("GRASPSAM_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("GRASPSAM_OFFLINE", raising=False)
    return tmp_path / "home" / "checkpoints"


@pytest.fixture
def served(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """mobile_sam's registry entry pointed at a local file with its real size and SHA-256."""
    source = tmp_path / "served" / "mobile_sam.pt"
    source.parent.mkdir()
    source.write_bytes(b"not really a checkpoint, but 48 bytes of it...!")
    spec = dataclasses.replace(
        backbones.BACKBONES["mobile_sam"], url=source.as_uri(), size=source.stat().st_size,
        sha256=hashlib.sha256(source.read_bytes()).hexdigest(),
    )
    monkeypatch.setitem(backbones.BACKBONES, "mobile_sam", spec)
    return source


def test_list_shows_official_files_and_bundled_models(cache: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "weights.json"
    assert main(["weights", "list", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert str(cache) in text and "not cached" in text
    report = json.loads(out.read_text())
    official = {r["name"]: r for r in report["official"]}
    assert set(official) == {"mobile_sam", "efficient_sam_vitt", "efficient_sam_vits"}
    assert official["mobile_sam"]["path"] == str(cache / "mobile_sam.pt")
    assert not official["mobile_sam"]["present"]
    assert official["mobile_sam"]["url"].startswith("https://")
    bundled = {r["name"]: r for r in report["bundled"]}
    assert {"graspsam_default", "grasp_outcome_default"} <= set(bundled)
    for row in bundled.values():
        assert Path(row["path"]).exists() and row["size"] > 1_000_000


def test_download_verifies_then_path_finds_it(cache: Path, served: Path, capsys) -> None:
    assert main(["weights", "path", "mobile_sam"]) == 1
    assert "weights download mobile_sam" in capsys.readouterr().err
    assert main(["weights", "download", "mobile_sam", "--quiet"]) == 0
    assert (cache / "mobile_sam.pt").read_bytes() == served.read_bytes()
    assert "SHA-256 checked" in capsys.readouterr().out
    assert main(["weights", "path", "mobile_sam"]) == 0
    assert capsys.readouterr().out.strip() == str(cache / "mobile_sam.pt")
    # A cached file is checked again rather than trusted: damage it and the download refuses it.
    (cache / "mobile_sam.pt").write_bytes(b"x" * served.stat().st_size)
    assert main(["weights", "download", "mobile_sam", "--quiet"]) == 1
    assert "corrupt or a different file" in capsys.readouterr().err


def test_a_download_that_does_not_match_the_pin_leaves_nothing(cache: Path, served: Path, capsys) -> None:
    served.write_bytes(served.read_bytes().upper())  # same size, other bytes
    assert main(["weights", "download", "mobile_sam", "--quiet"]) == 1
    assert "SHA-256" in capsys.readouterr().err
    assert not cache.exists() or not any(cache.iterdir())  # neither the file nor a .part


def test_offline_and_unreachable_say_where_to_put_the_file(
    cache: Path, served: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    monkeypatch.setenv("GRASPSAM_OFFLINE", "1")
    assert main(["weights", "download", "mobile_sam", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "GRASPSAM_OFFLINE" in err and str(cache / "mobile_sam.pt") in err
    monkeypatch.delenv("GRASPSAM_OFFLINE")
    served.unlink()
    assert main(["weights", "download", "mobile_sam", "--quiet"]) == 1
    assert "could not download" in capsys.readouterr().err


def test_bad_requests_are_usage_errors(cache: Path, capsys) -> None:
    assert main(["weights", "download"]) == 2
    assert "or pass --all" in capsys.readouterr().err
    assert main(["weights", "download", "mobile_sam_sim"]) == 2  # no official file
    assert "no official checkpoint for ['mobile_sam_sim']" in capsys.readouterr().err
    assert main(["weights", "path", "nothing"]) == 2
    assert "unknown weight file 'nothing'" in capsys.readouterr().err
    assert main(["weights", "path", "graspsam_default"]) == 0
    assert Path(capsys.readouterr().out.strip()).is_file()
