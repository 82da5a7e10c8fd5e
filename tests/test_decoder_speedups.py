"""The per-prompt fast paths (decoder and post-processing) compute what the plain code computes.

Few-key attention as matmul / softmax / matmul, the grasp header as products, the cached dense
positional encoding, ConvTranspose + GELU fused, the folded refinement's inference product order
and the Gaussian blur's gathered operand; each is checked against the reference, and each check
that a path is taken fails if it is not.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from graspsam.modeling import common, fused_ops, transformer
from graspsam.modeling.fast_paths import fast_paths
from graspsam.modeling.grasp_decoder import GraspHeader, _refine, project_refined
from graspsam.modeling.prompt_encoder import PositionEmbeddingRandom
from graspsam.structures import map_filters

RTOL = 1e-5
needs_onednn = pytest.mark.skipif(not fused_ops._AVAILABLE, reason="this torch build has no oneDNN kernels")


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-12)).item()


def _count_sdpa(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls = [0]
    real = F.scaled_dot_product_attention

    def counted(*args, **kwargs):
        calls[0] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(transformer.F, "scaled_dot_product_attention", counted)
    return calls


@pytest.mark.parametrize("queries, keys, sdpa", [(300, 12, False), (12, 300, True), (5, 64, False),
                                                  (5, 65, True)])
def test_attention_takes_matmul_softmax_for_few_keys_and_equals_plain(monkeypatch, queries, keys, sdpa):
    torch.manual_seed(0)
    attn = transformer.Attention(32, 4, downsample_rate=2)
    q, k = torch.randn(2, queries, 32), torch.randn(2, keys, 32)
    with fast_paths(False):
        ref = attn(q, k, k)
    calls = _count_sdpa(monkeypatch)
    with torch.no_grad():
        out = attn(q, k, k)
    assert calls[0] == int(sdpa)
    assert _rel(out, ref) < RTOL


def test_grasp_header_products_equal_the_convs_and_their_gradients():
    torch.manual_seed(0)
    header = GraspHeader()
    with torch.no_grad():
        for m in (header.quality, header.width, header.angle_cos, header.angle_sin):
            m.weight.uniform_(-2, 2)
    x = torch.randn(3, 4, 9, 11).contiguous(memory_format=torch.channels_last)
    grads = {}
    outs = {}
    for fast in (True, False):
        header.zero_grad(set_to_none=True)
        with fast_paths(fast):
            out = header(x)
        sum((v * (i + 1)).sum() for i, v in enumerate(out.values())).backward()
        outs[fast] = {k: v.detach() for k, v in out.items()}
        grads[fast] = [p.grad.clone() for p in header.parameters()]
    for key in outs[False]:
        torch.testing.assert_close(outs[True][key], outs[False][key], rtol=0, atol=0)
    for a, b in zip(grads[True], grads[False]):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)


def test_grasp_header_fast_path_runs_no_convolution(monkeypatch):
    header = GraspHeader()

    def refuse(*args, **kwargs):
        raise AssertionError("the grasp header ran a convolution on the fast path")

    monkeypatch.setattr(torch.nn.Conv2d, "_conv_forward", refuse)
    out = header(torch.randn(1, 4, 3, 3))
    assert set(out) == {"quality", "width", "angle_cos", "angle_sin"}
    with fast_paths(False), pytest.raises(AssertionError, match="convolution"):
        header(torch.randn(1, 4, 3, 3))


def test_dense_pe_is_cached_at_inference_and_refreshed_when_the_matrix_changes():
    pe = PositionEmbeddingRandom(16)
    with torch.inference_mode():
        first = pe((8, 6))
        assert pe((8, 6)) is first
        assert pe((6, 8)) is not first  # another size, another encoding
    with torch.no_grad():
        pe.positional_encoding_gaussian_matrix.mul_(3)  # what load_state_dict does: in place
    with torch.inference_mode():
        refreshed = pe((8, 6))
    with fast_paths(False):
        expected = pe((8, 6))
    torch.testing.assert_close(refreshed, expected, rtol=0, atol=0)
    assert not torch.equal(refreshed, first)
    # Outside inference mode nothing cached is handed out (it could not enter autograd).
    assert not pe((8, 6)).is_inference()


@needs_onednn
def test_upscaling_fuses_conv_transpose_and_gelu_at_inference_only(monkeypatch):
    torch.manual_seed(0)
    up = common.UpscalingSequential(
        common.ConvTranspose2x2(16, 8), common.LayerNorm2d(8), torch.nn.GELU(),
        common.ConvTranspose2x2(8, 4), torch.nn.Identity(), torch.nn.GELU(),
    )
    plain = torch.nn.Sequential(*up)  # the same modules, the plain Sequential
    x = torch.randn(2, 16, 5, 6).contiguous(memory_format=torch.channels_last)
    with fast_paths(False):
        ref = plain(x)
    calls = [0]
    real = common.linear_gelu

    def counted(*args):
        calls[0] += 1
        return real(*args)

    monkeypatch.setattr(common, "linear_gelu", counted)
    with torch.inference_mode():
        out = up(x)
    assert calls[0] == 1  # the second ConvTranspose: the first has a LayerNorm before its GELU
    assert out.shape == ref.shape == (2, 4, 20, 24)
    assert _rel(out, ref) < RTOL
    training = up(x.requires_grad_(True))  # gradients needed: the plain ops
    assert calls[0] == 1 and training.requires_grad
    assert _rel(training.detach(), ref) < RTOL


def test_folded_refinement_inference_order_equals_the_training_order():
    torch.manual_seed(1)
    refine = _refine()
    x = torch.randn(2, 32, 12, 10).contiguous(memory_format=torch.channels_last)
    vectors = torch.randn(2, 4, 32)
    with torch.no_grad():
        inference = project_refined(refine, x, vectors)
        expected = (vectors @ refine(x).flatten(2)).view(2, 4, 12, 10)
    training = project_refined(refine, x.requires_grad_(True), vectors)
    assert training.requires_grad
    torch.testing.assert_close(inference, training.detach(), rtol=1e-6, atol=1e-5)
    torch.testing.assert_close(inference, expected, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("shape, sigma", [((3, 70, 45), 2.0), ((1, 33, 64), 0.5), ((2, 5, 7), 1.0)])
def test_gaussian_blur_equals_a_direct_separable_convolution(shape, sigma):
    x = torch.rand(shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64).float()
    k = map_filters._gaussian_kernel(sigma, x.device, torch.float64)
    r = (len(k) - 1) // 2
    # 'nearest' borders: replicate, then a plain 1-D convolution along each axis, in float64.
    xd = F.pad(x.double()[:, None], (r, r, r, r), mode="replicate")
    ref = F.conv2d(F.conv2d(xd, k.view(1, 1, 1, -1)), k.view(1, 1, -1, 1))[:, 0]
    out = map_filters.gaussian_blur(x, sigma)
    assert out.shape == x.shape
    torch.testing.assert_close(out.double(), ref, rtol=0, atol=2e-6)


@pytest.mark.parametrize("smoothing", ["vector", "angle"])
def test_decoding_low_res_angle_and_width_maps_equals_decoding_their_upsampling(smoothing):
    from graspsam.structures.grasp_maps import decode_grasp_maps

    g = torch.Generator().manual_seed(3)
    low = {k: torch.rand(2, 24, 20, generator=g) for k in ("quality", "cos", "sin", "width")}
    low["cos"], low["sin"] = low["cos"] * 2 - 1, low["sin"] * 2 - 1

    def up(t: torch.Tensor) -> torch.Tensor:
        return t.repeat_interleave(4, -2).repeat_interleave(4, -1)

    kwargs = {"width_scale": 50.0, "top_k": 3, "min_distance": 6, "threshold": 0.3,
              "angle_smoothing": smoothing}
    full = decode_grasp_maps(up(low["quality"]), up(low["cos"]), up(low["sin"]), up(low["width"]), **kwargs)
    stepped = decode_grasp_maps(up(low["quality"]), low["cos"], low["sin"], low["width"], map_step=4,
                                **kwargs)
    assert sum(len(a) for a in full) > 2  # peaks were found: the comparison is not vacuous
    for a, b in zip(full, stepped):
        np.testing.assert_array_equal(a.center, b.center)
        np.testing.assert_array_equal(a.angle, b.angle)
        np.testing.assert_array_equal(a.width, b.width)
    with pytest.raises(ValueError, match="angle_cos has shape"):
        decode_grasp_maps(up(low["quality"]), low["cos"], low["sin"], low["width"], map_step=2, **kwargs)
    with pytest.raises(ValueError, match="map_step"):
        decode_grasp_maps(low["quality"], low["cos"], low["sin"], low["width"], map_step=0, **kwargs)
