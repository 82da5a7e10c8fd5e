"""Opt-in int8 inference: the image encoder's linear layers quantised, nothing else, outputs close."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from graspsam.inference.predictor import GraspPredictor
from graspsam.modeling.quantization import (
    is_quantized,
    quantization_unavailable_reason,
    quantize_encoder_linears,
)
from graspsam.modeling.registry import build_graspsam

pytestmark = pytest.mark.skipif(quantization_unavailable_reason() is not None,
                                reason=str(quantization_unavailable_reason()))


def _dynamic_linears(module: nn.Module) -> int:
    from torch.ao.nn.quantized.dynamic import Linear as DynamicLinear

    return sum(isinstance(m, DynamicLinear) for m in module.modules())


def _image(size: int = 96) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (size, size, 3), dtype=np.uint8)


@pytest.mark.parametrize("backbone", ["mobile_sam_tiny", "efficient_sam_tiny"])
def test_int8_predictor_quantises_the_encoder_linears_only(backbone):
    model = build_graspsam("graspsam_tiny_rein", backbone=backbone, seed=0)
    linears = sum(type(m) is nn.Linear for m in model.sam.image_encoder.modules())
    pred = GraspPredictor(model, precision="int8")
    assert pred.precision == "int8" and linears > 0
    assert _dynamic_linears(model.sam.image_encoder) == linears
    for part in (model.sam.mask_decoder, model.sam.prompt_encoder, model.decoder, model.adapter):
        assert _dynamic_linears(part) == 0
    assert quantize_encoder_linears(model) == 0  # a second predictor on the same model changes nothing
    pred.set_image(_image())
    res = pred.predict(point_coords=[[40, 50]], point_labels=[1], top_k=3)
    assert res.mask.shape == (96, 96) and np.isfinite(res.maps["quality"]).all()


def test_int8_outputs_are_close_to_float32_but_not_equal():
    float_model = build_graspsam("graspsam_tiny_rein", seed=0)
    int8_model = build_graspsam("graspsam_tiny_rein", seed=0)
    quantize_encoder_linears(int8_model)
    s = float_model.img_size
    x = torch.randn(1, 3, s, s, generator=torch.Generator().manual_seed(1))
    coords = torch.tensor([[[[30.0, 40.0], [50.0, 20.0]]]])
    with torch.inference_mode():
        a = float_model.eval()(x, coords)
        b = int8_model.eval()(x, coords)
    for name in ("mask", "quality", "angle_cos", "angle_sin", "width"):
        ref, got = getattr(a, name), getattr(b, name)
        rel = float(((got - ref).abs() / (1 + ref.abs())).max())
        assert 0 < rel < 0.2, (name, rel)


def test_int8_keeps_a_lora_update_on_the_quantised_layers():
    model = build_graspsam("graspsam_tiny_lora", seed=0)
    with torch.no_grad():
        for name, p in model.adapter.named_parameters():
            if name.endswith("lora_b.weight"):
                p.normal_(0, 0.5, generator=torch.Generator().manual_seed(2))
    quantize_encoder_linears(model)
    s = model.img_size
    x = torch.randn(1, 3, s, s, generator=torch.Generator().manual_seed(1))
    assert is_quantized(model)
    plain = build_graspsam("graspsam_tiny_none", seed=0)  # the same frozen SAM, no adapter
    quantize_encoder_linears(plain)
    with torch.inference_mode():
        with_lora = model.eval().encode_image(x).embedding
        without = plain.eval().encode_image(x).embedding
    assert (with_lora - without).abs().max() > 1e-3


def test_int8_is_refused_where_it_cannot_run():
    with pytest.raises(TypeError, match=r"sam\.image_encoder"):
        quantize_encoder_linears(nn.Linear(2, 2))
    with pytest.raises(ValueError, match="precision must be one of"):
        GraspPredictor(build_graspsam("graspsam_tiny_rein", seed=0), precision="int4")


def test_cli_precision_accepts_int8():
    from graspsam.apps.cli import build_parser

    parser = build_parser()
    for argv in (["predict", "img.png", "--point", "1,2", "--precision", "int8"],
                 ["serve", "--precision", "int8"], ["benchmark", "--precision", "int8"]):
        assert parser.parse_args(argv).precision in ("int8", ["int8"])


def test_benchmark_times_int8_on_a_copy_and_compares_it_with_float32():
    from graspsam.inference.benchmark import run_benchmark

    report = run_benchmark(backbones=["tiny"], precisions=("float32", "int8"), image_size=64, many=2,
                           points_per_prompt=1, repeats=1, warmup=0, threads=None, log=None)
    entry = report["results"]["tiny_rein"]
    assert {"float32", "int8", "int8_vs_float32", "float32_vs_plain"} <= set(entry)
    # Had int8 converted the model the float32 predictor holds, the two would agree exactly.
    assert entry["int8_vs_float32"]["max_abs_diff_quality"] > 0
    assert entry["int8_vs_float32"]["mask_iou"] > 0.5
    assert entry["float32_vs_plain"]["max_abs_diff_quality"] < 1e-4
