"""Checkpoint files: official containers, strict loading, unsafe pickles, cache and download."""

from __future__ import annotations

import io
import os
import pickle
import zipfile
from pathlib import Path

import pytest
import torch

from graspsam.modeling import CheckpointError, build_sam, read_state_dict
from graspsam.modeling import weights as W

# ----------------------------------------------------------------------------- helpers


def synthetic_from_tsv(tsv: Path, seed: int) -> dict[str, torch.Tensor]:
    """Random tensors with every key/shape/dtype of an official key list."""
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for line in tsv.read_text().splitlines():
        key, shape, dtype = line.split("\t")
        dims = tuple(int(d) for d in shape.strip("()").split(",") if d.strip())
        if dtype == "int64":
            sd[key] = torch.zeros(dims, dtype=torch.int64)
        elif key.endswith("running_var"):
            sd[key] = torch.rand(dims, generator=g) + 0.5
        else:
            sd[key] = torch.randn(dims, generator=g) * 0.02
    return sd


def synthetic_from_model(name: str, seed: int = 1, **overrides) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sd = build_sam(name, **overrides).state_dict()
    return {
        k: (torch.randn(v.shape, generator=g) * 0.02 if v.is_floating_point() else v.clone())
        for k, v in sd.items()
    }


def write(sd: dict, path: Path, container: str) -> Path:
    """Write ``sd`` like the official files: flat, {'model': ...}, or a zip holding the .pt."""
    if container == "flat":
        torch.save(sd, path)
    elif container == "model":
        torch.save({"model": sd}, path)
    elif container == "zip":
        buf = io.BytesIO()
        torch.save({"model": sd}, buf)
        inner = path.name.removesuffix(".zip")
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
            zf.writestr(inner, buf.getvalue())
    else:
        raise AssertionError(container)
    return path


def same_weights(model: torch.nn.Module, sd: dict[str, torch.Tensor]) -> bool:
    msd = model.state_dict()
    return all(torch.equal(msd[k], v) for k, v in sd.items() if k in msd)


# ----------------------------------------------------------------------------- official formats

OFFICIAL_FORMATS = [
    ("mobile_sam", "mobile_sam.pt", "flat"),
    ("efficient_sam_vitt", "efficient_sam_vitt.pt", "model"),
    ("efficient_sam_vits", "efficient_sam_vits.pt.zip", "zip"),
]


@pytest.mark.parametrize(("name", "filename", "container"), OFFICIAL_FORMATS)
def test_synthetic_official_checkpoint_loads_strictly(name, filename, container, reference_dir, tmp_path):
    sd = synthetic_from_tsv(reference_dir / "checkpoint_keys" / f"{name}.tsv", seed=3)
    path = write(sd, tmp_path / filename, container)
    sam = build_sam(name, checkpoint=path)
    assert same_weights(sam, sd)
    assert set(sam.state_dict()) == set(sd)


def test_full_size_mobile_sam_forward_at_1024(reference_dir, tmp_path):
    sd = synthetic_from_tsv(reference_dir / "checkpoint_keys" / "mobile_sam.tsv", seed=4)
    sam = build_sam("mobile_sam", checkpoint=write(sd, tmp_path / "mobile_sam.pt", "flat")).eval()
    x = torch.randn(1, 3, 1024, 1024, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        emb, interm = sam.image_encoder(x)
        assert emb.shape == (1, 256, 64, 64)
        assert [t.shape for t in interm] == [(1, 64, 64, 160)]
        pts = (torch.tensor([[[512.0, 400.0], [100.0, 900.0]]]), torch.tensor([[1, 0]]))
        masks, iou = sam.predict_masks(
            emb, pts, torch.tensor([[50.0, 60.0, 700.0, 800.0]]), multimask_output=True
        )
    assert masks.shape == (1, 3, 256, 256) and iou.shape == (1, 3)
    assert torch.isfinite(emb).all() and torch.isfinite(masks).all()


@pytest.mark.parametrize(
    ("name", "container"),
    [("mobile_sam_tiny", "flat"), ("efficient_sam_tiny", "model"), ("efficient_sam_tiny", "zip")],
)
def test_tiny_checkpoint_round_trip_and_forward(name, container, tmp_path):
    sd = synthetic_from_model(name)
    suffix = ".pt.zip" if container == "zip" else ".pt"
    sam = build_sam(name, checkpoint=write(sd, tmp_path / f"ckpt{suffix}", container)).eval()
    assert same_weights(sam, sd)
    x = torch.randn(2, 3, sam.img_size, sam.img_size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        emb, _ = sam.image_encoder(x)
        masks, iou = sam.predict_masks(emb, (torch.full((2, 1, 2), 40.0), torch.ones(2, 1, dtype=torch.long)))
    assert emb.shape == (2, 256, 8, 8) and masks.shape == (2, 1, 32, 32) and iou.shape == (2, 1)


def test_safetensors_checkpoint(tmp_path):
    from safetensors.torch import save_file

    sd = synthetic_from_model("efficient_sam_tiny")
    save_file(sd, tmp_path / "w.safetensors")
    assert same_weights(build_sam("efficient_sam_tiny", checkpoint=tmp_path / "w.safetensors"), sd)


# ----------------------------------------------------------------------------- strict errors


def test_missing_key_is_named(tmp_path):
    sd = synthetic_from_model("efficient_sam_tiny")
    del sd["mask_decoder.iou_token.weight"]
    with pytest.raises(CheckpointError, match=r"missing keys: mask_decoder\.iou_token\.weight"):
        build_sam("efficient_sam_tiny", checkpoint=write(sd, tmp_path / "a.pt", "model"))


def test_unexpected_key_is_named(tmp_path):
    sd = synthetic_from_model("mobile_sam_tiny")
    sd["image_encoder.extra.weight"] = torch.zeros(3)
    with pytest.raises(CheckpointError, match=r"unexpected keys: image_encoder\.extra\.weight"):
        build_sam("mobile_sam_tiny", checkpoint=write(sd, tmp_path / "a.pt", "flat"))


def test_misshaped_key_is_named(tmp_path):
    sd = synthetic_from_model("mobile_sam_tiny")
    sd["prompt_encoder.not_a_point_embed.weight"] = torch.zeros(1, 128)
    with pytest.raises(
        CheckpointError,
        match=r"mis-shaped keys: prompt_encoder\.not_a_point_embed\.weight "
        r"\(checkpoint \(1, 128\), model \(1, 256\)\)",
    ):
        build_sam("mobile_sam_tiny", checkpoint=write(sd, tmp_path / "a.pt", "flat"))


def test_wrong_family_checkpoint_fails(tmp_path):
    sd = synthetic_from_model("efficient_sam_tiny")
    with pytest.raises(CheckpointError, match=r"missing keys: .*unexpected keys:"):
        build_sam("mobile_sam_tiny", checkpoint=write(sd, tmp_path / "a.pt", "model"))


def test_drop_list_only_covers_the_tinyvit_head(tmp_path):
    sd = synthetic_from_model("mobile_sam_tiny")
    path = write(sd, tmp_path / "with_head.pt", "flat")
    # A model built without the unused classifier skips exactly those checkpoint keys...
    sam = build_sam("mobile_sam_tiny", checkpoint=path, classification_head=False)
    assert same_weights(sam, sd)
    skipped = W.load_state_dict_strict(sam, sd, optional_prefixes=W.OPTIONAL_KEYS["mobile_sam"])
    assert sorted(skipped) == sorted(
        k for k in sd if k.startswith(("image_encoder.head.", "image_encoder.norm_head."))
    )
    # ...and a checkpoint without them still loads into the full model.
    no_head = {k: v for k, v in sd.items() if k not in skipped}
    build_sam("mobile_sam_tiny", checkpoint=write(no_head, tmp_path / "no_head.pt", "flat"))
    # EfficientSAM has no optional keys at all.
    assert W.OPTIONAL_KEYS["efficient_sam"] == ()


def test_non_tensor_entries_and_unknown_layout_are_refused(tmp_path):
    torch.save({"model": {"a": torch.zeros(1)}, "epoch": 3}, tmp_path / "ok.pt")
    assert set(read_state_dict(tmp_path / "ok.pt")) == {"a"}
    torch.save({"weights": {"a": torch.zeros(1)}}, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="not tensors"):
        read_state_dict(tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="not found"):
        read_state_dict(tmp_path / "nope.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x00not a checkpoint")
    with pytest.raises(CheckpointError, match="not a plain tensor checkpoint"):
        read_state_dict(tmp_path / "junk.pt")


def test_zip_with_several_checkpoints_is_ambiguous(tmp_path):
    with zipfile.ZipFile(tmp_path / "two.zip", "w") as zf:
        zf.writestr("a.pt", b"x")
        zf.writestr("b.pt", b"y")
    with pytest.raises(CheckpointError, match="exactly one"):
        read_state_dict(tmp_path / "two.zip")


# ----------------------------------------------------------------------------- unsafe pickles


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_plain_pickle_calling_os_system_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    with open(path, "wb") as f:
        pickle.dump({"model": _Evil(marker)}, f)
    with pytest.raises(CheckpointError, match="refused"):
        read_state_dict(path)
    assert not marker.exists()


def test_torch_file_with_code_is_refused_also_inside_a_zip(tmp_path):
    marker = tmp_path / "pwned"
    torch.save({"model": {"w": torch.zeros(1)}, "payload": _Evil(marker)}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="refused"):
        build_sam("efficient_sam_tiny", checkpoint=tmp_path / "evil.pt")
    with zipfile.ZipFile(tmp_path / "evil.pt.zip", "w") as zf:
        zf.write(tmp_path / "evil.pt", "evil.pt")
    with pytest.raises(CheckpointError, match="refused"):
        read_state_dict(tmp_path / "evil.pt.zip")
    assert not marker.exists()


# ----------------------------------------------------------------------------- cache and network


@pytest.fixture
def no_network(monkeypatch):
    def fail(url, dst, progress):
        raise AssertionError(f"network used for {url}")

    monkeypatch.setattr(W, "_fetch_url", fail)


def test_cache_dir_honours_graspsam_home(monkeypatch, tmp_path):
    monkeypatch.setenv("GRASPSAM_HOME", str(tmp_path))
    assert W.cache_dir() == tmp_path / "checkpoints"
    monkeypatch.delenv("GRASPSAM_HOME")
    assert W.cache_dir() == Path(torch.hub.get_dir()) / "checkpoints"


def test_local_path_never_touches_the_network(no_network, tmp_path, monkeypatch):
    monkeypatch.setenv("GRASPSAM_HOME", str(tmp_path / "home"))
    sd = synthetic_from_model("mobile_sam_tiny")
    assert same_weights(build_sam("mobile_sam_tiny", checkpoint=write(sd, tmp_path / "m.pt", "flat")), sd)
    assert not (tmp_path / "home").exists()


def test_offline_error_says_which_file_to_put_where(monkeypatch, tmp_path, no_network):
    monkeypatch.setenv("GRASPSAM_HOME", str(tmp_path))
    monkeypatch.setenv("GRASPSAM_OFFLINE", "1")
    with pytest.raises(CheckpointError) as info:
        build_sam("efficient_sam_vitt", checkpoint="pretrained")
    msg = str(info.value)
    assert "efficient_sam_vitt.pt" in msg and str(tmp_path / "checkpoints" / "efficient_sam_vitt.pt") in msg
    assert "https://github.com/yformer/EfficientSAM/raw/main/weights/efficient_sam_vitt.pt" in msg


def test_failed_download_error_names_the_destination(monkeypatch, tmp_path):
    import urllib.error

    def unreachable(url, dst, progress):
        Path(dst).write_bytes(b"partial")
        raise urllib.error.URLError("no route to host")

    monkeypatch.setattr(W, "_fetch_url", unreachable)
    monkeypatch.setenv("GRASPSAM_HOME", str(tmp_path))
    monkeypatch.delenv("GRASPSAM_OFFLINE", raising=False)
    with pytest.raises(
        CheckpointError, match=r"could not download .*mobile_sam\.pt.*put it at .*mobile_sam\.pt"
    ):
        build_sam("mobile_sam", checkpoint="pretrained")
    assert list((tmp_path / "checkpoints").iterdir()) == []  # no partial file left behind


def test_download_verifies_hash_and_caches(monkeypatch, tmp_path):
    monkeypatch.setenv("GRASPSAM_HOME", str(tmp_path))
    monkeypatch.delenv("GRASPSAM_OFFLINE", raising=False)
    payload = io.BytesIO()
    torch.save({"a": torch.arange(3)}, payload)
    data = payload.getvalue()
    import hashlib

    good = hashlib.sha256(data).hexdigest()
    calls = []

    def fake(url, dst, progress):
        calls.append(url)
        Path(dst).write_bytes(data)

    monkeypatch.setattr(W, "_fetch_url", fake)
    with pytest.raises(CheckpointError, match="SHA-256"):
        W.download("https://example.invalid/x.pt", "x.pt", sha256="0" * 64, progress=False)
    assert not (tmp_path / "checkpoints" / "x.pt").exists()
    with pytest.raises(CheckpointError, match="bytes, expected"):
        W.download("https://example.invalid/x.pt", "x.pt", size=len(data) + 1, progress=False)
    path = W.download("https://example.invalid/x.pt", "x.pt", size=len(data), sha256=good, progress=False)
    assert path == tmp_path / "checkpoints" / "x.pt" and path.read_bytes() == data
    n = len(calls)
    assert W.download("https://example.invalid/x.pt", "x.pt", sha256=good) == path
    assert len(calls) == n  # second call served from the cache


def test_cached_file_with_wrong_hash_is_rejected(monkeypatch, tmp_path, no_network):
    monkeypatch.setenv("GRASPSAM_HOME", str(tmp_path))
    (tmp_path / "checkpoints").mkdir()
    torch.save(
        {"model": synthetic_from_model("efficient_sam_tiny")},
        tmp_path / "checkpoints" / "efficient_sam_vitt.pt",
    )
    with pytest.raises(CheckpointError, match="SHA-256"):
        build_sam("efficient_sam_vitt", checkpoint="pretrained")


@pytest.mark.parametrize("name", [n for n, _, _ in OFFICIAL_FORMATS])
def test_real_official_checkpoint_when_present(name):
    """Runs only where the official file sits in the cache (it cannot be downloaded in CI)."""
    import numpy as np

    from graspsam.modeling import get_backbone

    path = W.cache_dir() / get_backbone(name).filename
    if not path.is_file():
        pytest.skip(f"official {path.name} not present; put it at {path} to run this check")
    sam = build_sam(name, checkpoint="pretrained").eval()
    image = np.zeros((240, 320, 3), dtype=np.uint8)
    image[60:180, 100:220] = (200, 40, 40)  # a red square on black
    masks, iou, _ = sam.predict(image, point_coords=[[160, 120]], point_labels=[1])
    assert masks.shape == (3, 240, 320) and np.isfinite(iou).all()
    assert masks[:, 120, 160].any()  # the clicked pixel is inside at least one mask


def test_tiny_config_has_no_pretrained_file():
    with pytest.raises(CheckpointError, match="no official checkpoint"):
        build_sam("mobile_sam_tiny", checkpoint="pretrained")
