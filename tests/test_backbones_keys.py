"""State-dict layout and parameter counts of the full-size backbones (built on the meta device)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from graspsam.modeling import build_sam, list_backbones

OFFICIAL = ["mobile_sam", "efficient_sam_vitt", "efficient_sam_vits"]


def read_tsv(path: Path) -> list[tuple[str, tuple[int, ...], str]]:
    rows = []
    for line in path.read_text().splitlines():
        key, shape, dtype = line.split("\t")
        dims = tuple(int(d) for d in shape.strip("()").split(",") if d.strip())
        rows.append((key, dims, dtype))
    return rows


def layout(model: torch.nn.Module) -> list[tuple[str, tuple[int, ...], str]]:
    return [(k, tuple(v.shape), str(v.dtype).removeprefix("torch.")) for k, v in model.state_dict().items()]


@pytest.mark.parametrize("name", OFFICIAL)
def test_state_dict_equals_official_key_list(name: str, reference_dir: Path) -> None:
    with torch.device("meta"):
        sam = build_sam(name)
    expected = read_tsv(reference_dir / "checkpoint_keys" / f"{name}.tsv")
    ours = layout(sam)
    missing = sorted({k for k, _, _ in expected} - {k for k, _, _ in ours})
    extra = sorted({k for k, _, _ in ours} - {k for k, _, _ in expected})
    assert not missing and not extra, f"missing {missing[:5]}, extra {extra[:5]}"
    assert dict((k, (s, d)) for k, s, d in ours) == dict((k, (s, d)) for k, s, d in expected)


@pytest.mark.parametrize(
    ("name", "image_encoder", "prompt_encoder", "mask_decoder", "total"),
    [
        # Figures of the issue / notes §1.1 (measured there on the official modules).
        ("mobile_sam", 6_065_532, 6_220, 4_058_340, 10_130_092),
        ("efficient_sam_vitt", 6_163_840, 1_024, 4_058_340, 10_223_204),
        ("efficient_sam_vits", 22_353_664, 1_024, 4_058_340, 26_413_028),
    ],
)
def test_parameter_counts(
    name: str, image_encoder: int, prompt_encoder: int, mask_decoder: int, total: int
) -> None:
    with torch.device("meta"):
        sam = build_sam(name)

    def count(m: torch.nn.Module) -> int:
        return sum(p.numel() for p in m.parameters())

    assert count(sam.image_encoder) == image_encoder
    assert count(sam.prompt_encoder) == prompt_encoder
    assert count(sam.mask_decoder) == mask_decoder
    assert count(sam) == total


def test_mobile_sam_without_head_has_9_81m_parameters() -> None:
    with torch.device("meta"):
        sam = build_sam("mobile_sam", classification_head=False)
    assert sum(p.numel() for p in sam.parameters()) == 9_808_452
    assert not any(
        k.startswith(("image_encoder.head.", "image_encoder.norm_head.")) for k in sam.state_dict()
    )


def test_registry_lists_official_and_tiny_configs() -> None:
    names = list_backbones()
    for n in [*OFFICIAL, "mobile_sam_tiny", "efficient_sam_tiny"]:
        assert n in names


def test_non_persistent_buffers_stay_out_of_the_state_dict() -> None:
    sam = build_sam("mobile_sam_tiny")
    keys = set(sam.state_dict())
    assert "pixel_mean" not in keys and "pixel_std" not in keys
    assert not any(k.endswith("attention_bias_idxs") for k in keys)
    # ...but they exist as buffers, so .to(device) moves them.
    assert any(k.endswith("attention_bias_idxs") for k, _ in sam.named_buffers())
