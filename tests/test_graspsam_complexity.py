"""Parameter / FLOP counting, and the paper's backbone table (Params / Trainable / FLOPs).

Full-size models are counted on the meta device (about half a second each), so the 1 % check
against the paper runs in the normal suite.
"""

from __future__ import annotations

import pytest
import torch

from graspsam.modeling.complexity import (
    PAPER_COMPLEXITY,
    count_flops,
    count_parameters,
    format_complexity_table,
    model_complexity,
)
from graspsam.modeling.registry import build_graspsam


@pytest.fixture(scope="module")
def rein_rows() -> dict[str, object]:
    return {b: model_complexity(f"graspsam_{b}_rein") for b in PAPER_COMPLEXITY}


@pytest.mark.parametrize("backbone", sorted(PAPER_COMPLEXITY))
def test_macs_with_rein_within_one_percent_of_the_paper(rein_rows: dict, backbone: str) -> None:
    row = rein_rows[backbone]
    paper = PAPER_COMPLEXITY[backbone]
    assert row.img_size == 1024 and row.num_points == 10
    assert row.macs == row.flops // 2
    assert abs(row.macs / paper["macs"] - 1) < 0.01, (row.macs, paper["macs"])


@pytest.mark.parametrize("backbone", sorted(PAPER_COMPLEXITY))
def test_parameter_counts_explain_the_paper(rein_rows: dict, backbone: str) -> None:
    """Counted the paper's way (mask decoder twice, adapter not trainable) we land within 1 %."""
    row = rein_rows[backbone]
    paper = PAPER_COMPLEXITY[backbone]
    parts = row.params_parts
    assert row.params_total == sum(parts.values())
    assert row.params_trainable == parts["adapter"] + parts["decoder"]
    assert abs(row.decoder_trainable / paper["params_trainable"] - 1) < 0.01
    assert abs(row.paper_style_params_total / paper["params_total"] - 1) < 0.01
    # ... while our own deduplicated totals are well below the paper's (no double count).
    assert row.params_total < 0.95 * paper["params_total"]


def test_rein_and_lora_macs_match_their_formulas() -> None:
    """The adapters' extra MACs on EfficientSAM ViT-t at 1024 (N = 4096 tokens, C = 192, 12 blocks)."""
    n, c, m, layers = 4096, 192, 100, 12
    none = model_complexity("graspsam_efficient_sam_vitt_none")
    rein = model_complexity("graspsam_efficient_sam_vitt_rein")
    lora = model_complexity("graspsam_efficient_sam_vitt_lora")
    # softmax logits f.T^T, values S[:,1:].W(T[1:]), token projection, delta projection
    rein_macs = layers * (n * m * c + n * (m - 1) * c + (m - 1) * c * c + n * c * c)
    lora_macs = layers * (n * c * 4 + n * 4 * 3 * c)  # rank 4 on the fused qkv
    assert rein.flops_encode - none.flops_encode == 2 * rein_macs
    assert lora.flops_encode - none.flops_encode == 2 * lora_macs
    assert rein.flops_decode == none.flops_decode == lora.flops_decode


def test_counting_a_real_model_leaves_it_untouched() -> None:
    model = build_graspsam("graspsam_tiny_rein").train()
    flags = {n: p.requires_grad for n, p in model.named_parameters()}
    before = {k: v.clone() for k, v in model.state_dict().items()}
    flops = count_flops(model, num_points=10)
    assert flops["total"] == flops["encode"] + flops["decode"] > 0
    assert model.training and not model.sam.training
    assert flags == {n: p.requires_grad for n, p in model.named_parameters()}
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())
    # More prompt points cost more decoder FLOPs, never encoder FLOPs.
    more = count_flops(model, num_points=20)
    assert more["encode"] == flops["encode"] and more["decode"] > flops["decode"]
    params = count_parameters(model)
    assert params["total"] == sum(p.numel() for p in model.parameters())
    assert params["trainable"] == sum(p.numel() for _, p in model.trainable_parameters())


def test_table_prints_ours_beside_the_paper(rein_rows: dict) -> None:
    text = format_complexity_table(list(rein_rows.values()))
    for backbone, paper in PAPER_COMPLEXITY.items():
        line = next(x for x in text.splitlines() if x.startswith(f"graspsam_{backbone}_rein"))
        assert f"{paper['macs'] / 1e9:.2f}" in line
        assert f"{rein_rows[backbone].macs / 1e9:.2f}" in line


def test_info_command_reports_models(tmp_path) -> None:
    import json

    from graspsam.apps.cli import main

    out = tmp_path / "info.json"
    assert main(["info", "--json", str(out), "--model", "graspsam_mobile_sam_rein"]) == 0
    report = json.loads(out.read_text())
    rows = {m["name"]: m for m in report["models"]}
    for backbone in ("mobile_sam", "efficient_sam_vitt", "efficient_sam_vits"):
        for adapter in ("rein", "lora", "none"):
            row = rows[f"graspsam_{backbone}_{adapter}"]
            assert (row["backbone"], row["adapter"]) == (backbone, adapter)
            assert row["params_total"] > row["params_trainable"] > 0
            assert row["flops"] == 2 * row["macs"] > 0
    # The adapter costs MACs and trainable parameters on every backbone.
    for backbone in ("mobile_sam", "efficient_sam_vitt", "efficient_sam_vits"):
        none, rein = rows[f"graspsam_{backbone}_none"], rows[f"graspsam_{backbone}_rein"]
        assert rein["macs"] > none["macs"] and rein["params_trainable"] > none["params_trainable"]
    detail = report["model"]
    assert detail["name"] == "graspsam_mobile_sam_rein" and abs(detail["macs_vs_paper_percent"]) < 1
    assert detail["paper"]["macs"] == 52.03e9
    assert main(["info", "--model", "graspsam_nope"]) == 2
