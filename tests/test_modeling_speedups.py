"""The fast paths of the model code compute what the plain reference code computes.

Conv+BN folding (TinyViT), fused attention (EfficientSAM ViT, two-way transformer), the fused Rein
update and channels-last hand-overs are checked against ``fast_paths(False)`` in one process:
outputs and the gradients of the trainable parameters, plus the folded-weight cache's invalidation.
"""

from __future__ import annotations

import copy

import pytest
import torch

from graspsam.modeling import efficient_vit, transformer
from graspsam.modeling.fast_paths import fast_paths, fast_paths_enabled
from graspsam.modeling.graspsam import GraspSAM
from graspsam.modeling.registry import build_graspsam
from graspsam.modeling.tiny_vit_convs import Conv2dBN

FIELDS = ("mask", "quality", "angle_cos", "angle_sin", "width")
RTOL = 1e-5


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-12)).item()


def _randomise_bn(module: torch.nn.Module, seed: int = 0) -> None:
    """Non-trivial BatchNorm statistics and affine terms (fresh ones fold to almost the identity)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(torch.randn(n, generator=g) * 0.5)
                m.running_var.copy_(torch.rand(n, generator=g) + 0.2)
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                m.bias.copy_(torch.randn(n, generator=g) * 0.1)


def _frozen_conv_bn(seed: int = 0) -> Conv2dBN:
    torch.manual_seed(seed)
    m = Conv2dBN(8, 8, 3, 1, 1, groups=2)
    _randomise_bn(m, seed)
    return m.requires_grad_(False).eval()


def _plain(m: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    with fast_paths(False):
        return m(x)


def test_switch_restores_state():
    before = fast_paths_enabled()
    with fast_paths(not before):
        assert fast_paths_enabled() is (not before)
    assert fast_paths_enabled() is before


def test_conv_bn_folding_equals_conv_then_bn():
    m = _frozen_conv_bn()
    x = torch.randn(2, 8, 9, 9, generator=torch.Generator().manual_seed(1))
    ref = m.bn(m.c(x))
    out = m(x)
    assert m._folded is not None, "frozen eval-mode Conv2dBN did not take the folded path"
    assert _rel(out, ref) < RTOL
    assert _rel(_plain(m, x), ref) == 0.0
    # State-dict keys stay the official ones: the cache is not a buffer.
    assert sorted(m.state_dict()) == sorted(
        ["c.weight", "bn.weight", "bn.bias", "bn.running_mean", "bn.running_var", "bn.num_batches_tracked"]
    )


def test_folded_cache_is_invalidated():
    m = _frozen_conv_bn()
    x = torch.randn(1, 8, 7, 7, generator=torch.Generator().manual_seed(2))
    first = m(x)
    # Loading other weights (in-place copies) must recompute the folded weights.
    other = _frozen_conv_bn(seed=5)
    m.load_state_dict(other.state_dict())
    assert _rel(m(x), other.bn(other.c(x))) < RTOL
    assert _rel(m(x), first) > 1e-3
    # An in-place edit of a BN statistic.
    with torch.no_grad():
        m.bn.running_var.mul_(4.0)
    assert _rel(m(x), m.bn(m.c(x))) < RTOL
    # A deep copy edited afterwards does not reuse the original's cache (and vice versa).
    c = copy.deepcopy(m)
    with torch.no_grad():
        c.c.weight.neg_()
    assert _rel(c(x), c.bn(c.c(x))) < RTOL
    assert _rel(m(x), m.bn(m.c(x))) < RTOL


def test_unfrozen_or_training_bn_takes_the_plain_path():
    m = _frozen_conv_bn()
    x = torch.randn(4, 8, 5, 5, generator=torch.Generator().manual_seed(3))
    m.train()  # batch statistics: folding running statistics would be wrong
    assert torch.equal(m(x), _plain(m, x))
    m.eval().requires_grad_(True)
    out = m(x)
    out.sum().backward()
    assert m.c.weight.grad is not None and m.bn.weight.grad is not None


def test_folded_weights_made_under_inference_mode_can_train_later():
    m = _frozen_conv_bn()
    x = torch.randn(1, 8, 6, 6, generator=torch.Generator().manual_seed(4))
    with torch.inference_mode():
        m(x)  # fills the cache
    xg = x.clone().requires_grad_(True)
    m(xg).square().sum().backward()  # would fail if the cached weight were an inference tensor
    xr = x.clone().requires_grad_(True)
    m.bn(m.c(xr)).square().sum().backward()
    assert _rel(xg.grad, xr.grad) < RTOL


@pytest.mark.parametrize("heads", [1, 3])
def test_vit_attention_fused_equals_plain(heads):
    torch.manual_seed(0)
    attn = efficient_vit.Attention(24, heads)
    x = torch.randn(2, 50, 24)
    assert _rel(attn(x), _plain(attn, x)) < RTOL


def test_two_way_attention_fused_equals_plain():
    torch.manual_seed(0)
    attn = transformer.Attention(32, 4, downsample_rate=2)
    q, k = torch.randn(3, 7, 32), torch.randn(3, 64, 32)
    assert _rel(attn(q, k, k), _plain_call(attn, q, k, k)) < RTOL


def _plain_call(m: torch.nn.Module, *args: torch.Tensor) -> torch.Tensor:
    with fast_paths(False):
        return m(*args)


_MODELS: dict[tuple[str, str], GraspSAM] = {}


def _model(backbone: str, adapter: str) -> GraspSAM:
    if (backbone, adapter) not in _MODELS:
        model = build_graspsam(f"graspsam_tiny_{adapter}", backbone=backbone, seed=0)
        _randomise_bn(model)
        if model.adapter is not None:
            # Non-zero adapter updates (LoRA starts at B = 0, Rein at scale 1e-3) so they count.
            with torch.no_grad():
                for name, p in model.adapter.named_parameters():
                    if name.endswith("lora_b.weight"):
                        p.normal_(0, 0.05, generator=torch.Generator().manual_seed(1))
                    elif name.endswith("scale"):
                        p.fill_(0.5)
        _MODELS[(backbone, adapter)] = model
    return _MODELS[(backbone, adapter)]


def _inputs(model: GraspSAM, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    s = model.img_size
    images = torch.randn(2, 3, s, s, generator=g)
    coords = torch.rand(2, 2, 3, 2, generator=g) * s
    labels = torch.tensor([1, 0, 1]).expand(2, 2, 3).clone()
    return images, coords, labels


@pytest.mark.parametrize("backbone", ["mobile_sam_tiny", "efficient_sam_tiny"])
@pytest.mark.parametrize("adapter", ["rein", "lora", "none"])
def test_model_outputs_fast_equal_plain(backbone, adapter):
    model = _model(backbone, adapter).eval()
    images, coords, labels = _inputs(model)
    with torch.inference_mode():
        fast = model(images, coords, labels)
        with fast_paths(False):
            plain = model(images, coords, labels)
    for f in FIELDS:
        assert _rel(getattr(fast, f), getattr(plain, f)) < RTOL, f


def _grads(model: GraspSAM, fast: bool) -> dict[str, torch.Tensor]:
    images, coords, labels = _inputs(model, seed=1)
    model.train()
    model.zero_grad(set_to_none=True)
    with fast_paths(fast):
        out = model(images, coords, labels)
        loss = sum((getattr(out, f) * (i + 1)).square().mean() for i, f in enumerate(FIELDS))
        loss.backward()
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.requires_grad}


@pytest.mark.parametrize("backbone", ["mobile_sam_tiny", "efficient_sam_tiny"])
@pytest.mark.parametrize("adapter", ["rein", "lora"])
def test_trainable_gradients_fast_equal_plain(backbone, adapter):
    model = _model(backbone, adapter)
    fast, plain = _grads(model, True), _grads(model, False)
    assert fast.keys() == plain.keys() and any(n.startswith("adapter.") for n in fast)
    for name in plain:
        assert plain[name].abs().max() > 0, f"{name} got no gradient: the comparison would be vacuous"
        assert _rel(fast[name], plain[name]) < 1e-4, name
    assert all(p.grad is None for p in model.sam.parameters()), "frozen SAM parameters got gradients"


@pytest.mark.parametrize("backbone", ["mobile_sam_tiny", "efficient_sam_tiny"])
def test_frozen_prefix_builds_no_graph(backbone):
    """Before the first adapter the encoder is frozen and its input needs no gradient, so autograd
    records nothing there (no saved activations): TinyViT's stem + stage 0, EfficientSAM's patch
    embedding + block 0 (whose output is the early feature, taken before block 0's Rein)."""
    model = _model(backbone, "rein").train()
    enc = model.sam.image_encoder
    prefix = enc.layers[0] if backbone.startswith("mobile") else enc.blocks[0]
    seen: list[torch.Tensor] = []
    handle = prefix.register_forward_hook(lambda m, i, o: seen.append(o), prepend=True)
    try:
        images, coords, labels = _inputs(model)
        out = model(images, coords, labels)
    finally:
        handle.remove()
    assert len(seen) == 1
    assert seen[0].grad_fn is None and not seen[0].requires_grad
    assert out.quality.requires_grad  # while the adapted rest of the model does train


def test_fused_layernorm2d_matches_the_reference_arithmetic():
    from graspsam.modeling.common import LayerNorm2d

    torch.manual_seed(0)
    ln = LayerNorm2d(8)
    with torch.no_grad():
        ln.weight.uniform_(0.5, 1.5)
        ln.bias.uniform_(-1, 1)
    x = torch.randn(2, 8, 5, 7) * 3 + 1
    with fast_paths(False):
        ref = ln(x)
    with fast_paths(True):
        fast = ln(x)
    assert fast.shape == ref.shape
    assert _rel(fast, ref) < 1e-6


@pytest.mark.parametrize("tokens", [1, 4])
@pytest.mark.parametrize("channels_last", [False, True])
def test_folded_refinement_equals_conv_then_projection(tokens: int, channels_last: bool) -> None:
    from graspsam.modeling.grasp_decoder import _refine, project_refined

    torch.manual_seed(tokens)
    refine = _refine()
    torch.nn.init.normal_(refine[3].bias)  # a non-zero bias, so its term is checked too
    x = torch.randn(3, 32, 20, 24)
    vectors = torch.randn(3, tokens, 32)
    if channels_last:
        refine = refine.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        expected = (vectors @ refine(x).flatten(2)).view(3, tokens, 20, 24)
        got = project_refined(refine, x, vectors)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-4)
    # The borders are where a wrong shift direction shows first.
    torch.testing.assert_close(got[..., 0, :], expected[..., 0, :], rtol=1e-5, atol=1e-4)


fused_ops = pytest.importorskip("graspsam.modeling.fused_ops")
needs_onednn = pytest.mark.skipif(not fused_ops._AVAILABLE, reason="this torch build has no oneDNN kernels")


@needs_onednn
@pytest.mark.parametrize("stride, groups, channels_last", [(1, 1, True), (2, 1, False), (1, 6, True)])
def test_fused_conv_gelu_equals_conv_then_gelu(stride, groups, channels_last):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 6, 11, 11, generator=g)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    w, b = torch.randn(12, 6 // groups, 3, 3, generator=g), torch.randn(12, generator=g)
    ref = torch.nn.functional.gelu(torch.nn.functional.conv2d(x, w, b, stride, 1, 1, groups))
    out = fused_ops.conv2d_gelu(x, w, b, (stride, stride), (1, 1), (1, 1), groups)
    assert out.shape == ref.shape and _rel(out, ref) < RTOL


@needs_onednn
def test_fused_linear_gelu_equals_linear_then_gelu():
    g = torch.Generator().manual_seed(0)
    w, b = torch.randn(20, 8, generator=g), torch.randn(20, generator=g)
    for x in (torch.randn(5, 8, generator=g), torch.randn(2, 7, 8, generator=g),
              torch.randn(2, 8, 7, generator=g).transpose(1, 2)):  # a non-contiguous view
        ref = torch.nn.functional.gelu(torch.nn.functional.linear(x, w, b))
        assert _rel(fused_ops.linear_gelu(x, w, b), ref) < RTOL


@needs_onednn
def test_fusion_only_where_no_gradient_is_needed():
    gelu, x = torch.nn.GELU(), torch.randn(2, 3)
    w = torch.randn(3, 3)
    assert fused_ops.fusable(x, gelu, w)
    assert not fused_ops.fusable(x.requires_grad_(True), gelu, w)
    with torch.no_grad():
        assert fused_ops.fusable(x, gelu, w)
    x = x.detach()
    assert not fused_ops.fusable(x, gelu, w.requires_grad_(True))
    w = w.detach()
    assert not fused_ops.fusable(x, torch.nn.GELU(approximate="tanh"), w)
    assert not fused_ops.fusable(x, torch.nn.ReLU(), w)
    assert not fused_ops.fusable(x.double(), gelu, w)
    with torch.autocast("cpu", dtype=torch.float16):
        assert not fused_ops.fusable(x, gelu, w)
    with fast_paths(False):
        assert not fused_ops.fusable(x, gelu, w)


@needs_onednn
@pytest.mark.skipif(not fused_ops.BF16_AVAILABLE, reason="this CPU has no oneDNN bfloat16 kernels "
                    "(they need AVX512 BW/VL/DQ, AVX-NE-CONVERT or AMX)")
def test_fused_kernels_under_bfloat16_autocast_match_autocast():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 16, 12, 12, generator=g).contiguous(memory_format=torch.channels_last)
    w, b = torch.randn(32, 16, 1, 1, generator=g) * 0.2, torch.randn(32, generator=g)
    tokens, wl = torch.randn(2, 9, 16, generator=g), torch.randn(24, 16, generator=g) * 0.2
    F = torch.nn.functional
    xb = x.to(torch.bfloat16)  # what the layer after an autocast conv receives
    assert not fused_ops.fusable(xb, torch.nn.GELU(), w)  # bfloat16 outside autocast: plain path
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert fused_ops.fusable(x, torch.nn.GELU(), w) and fused_ops.fusable(xb, torch.nn.GELU(), w)
        pairs = [(fused_ops.conv2d_gelu(x, w, b, (1, 1), (0, 0), (1, 1), 1), F.gelu(F.conv2d(x, w, b))),
                 (fused_ops.conv2d_gelu(xb, w, b, (1, 1), (0, 0), (1, 1), 1), F.gelu(F.conv2d(xb, w, b))),
                 (fused_ops.linear_gelu(tokens, wl, b[:24]), F.gelu(F.linear(tokens, wl, b[:24])))]
    for out, ref in pairs:
        assert out.dtype == ref.dtype == torch.bfloat16
        assert _rel(out.float(), ref.float()) < 2e-2  # bfloat16 rounding, ~3 significant digits


@needs_onednn
def test_without_bfloat16_kernels_autocast_takes_the_plain_path(monkeypatch):
    """A CPU whose oneDNN refuses bfloat16 (no AVX512 / AMX) still runs bfloat16 autocast, unfused."""
    monkeypatch.setattr(fused_ops, "BF16_AVAILABLE", False)
    x, w = torch.randn(1, 16, 12, 12), torch.randn(32, 16, 1, 1)
    assert fused_ops.fusable(x, torch.nn.GELU(), w)  # float32 is unaffected
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not fused_ops.fusable(x, torch.nn.GELU(), w)
        assert not fused_ops.fusable(x.to(torch.bfloat16), torch.nn.GELU(), w)


@needs_onednn
def test_tiny_vit_uses_the_fused_kernels_at_inference_and_not_when_training(monkeypatch):
    from graspsam.modeling import tiny_vit, tiny_vit_convs

    calls = {"conv": 0, "linear": 0}

    def counting(name, fn):
        def wrapped(*args, **kwargs):
            calls[name] += 1
            return fn(*args, **kwargs)
        return wrapped

    monkeypatch.setattr(tiny_vit_convs, "conv2d_gelu", counting("conv", fused_ops.conv2d_gelu))
    monkeypatch.setattr(tiny_vit, "linear_gelu", counting("linear", fused_ops.linear_gelu))
    model = _model("mobile_sam_tiny", "rein").eval()
    images, coords, labels = _inputs(model)
    with torch.inference_mode():
        model(images, coords, labels)
    inference = dict(calls)
    assert inference["conv"] > 0 and inference["linear"] > 0
    # Training with Rein: the blocks after the first adapter need gradients, so their MLPs must not
    # take the autograd-less kernel (only the first block, before any adapter, may); the stem and
    # stage 0 still do. The gradients themselves are compared with the plain code's in
    # test_trainable_gradients_fast_equal_plain.
    calls.update(conv=0, linear=0)
    _grads(model, True)
    assert calls["linear"] <= 1 < inference["linear"] and 0 < calls["conv"] < inference["conv"]


def test_rein_update_backward_passes_gradcheck():
    from graspsam.modeling.adapters import _ReinUpdate

    g = torch.Generator().manual_seed(0)
    args = [torch.randn(*s, generator=g, dtype=torch.float64, requires_grad=True)
            for s in ((13, 6), (6, 5), (6, 6), (5, 6))]
    assert torch.autograd.gradcheck(lambda *a: _ReinUpdate.apply(*a, 0.4), args)
    # The first adapted block's input needs no gradient: only the adapter's operands get one.
    f = args[0].detach()
    out = _ReinUpdate.apply(f, *args[1:], 0.4)
    grads = torch.autograd.grad(out.square().sum(), args[1:])
    assert all(gr.abs().max() > 0 for gr in grads)


@pytest.mark.parametrize("input_needs_grad", [True, False])
def test_rein_fast_update_equals_plain(input_needs_grad):
    from graspsam.modeling.adapters import Rein

    torch.manual_seed(0)
    rein = Rein(2, 12, num_tokens=7, rank=3)
    with torch.no_grad():
        rein.scale.fill_(0.7)
        torch.nn.init.normal_(rein.mlp_delta_f.bias)  # the bias moves into the token matrix
    x = torch.randn(2, 5, 4, 12, requires_grad=input_needs_grad)
    results = {}
    for fast in (True, False):
        rein.zero_grad(set_to_none=True)
        x.grad = None
        with fast_paths(fast):
            out = rein(x, 1)
            (out * torch.linspace(-1, 2, out.numel()).view(out.shape)).sum().backward()
        grads = {n: p.grad.clone() for n, p in rein.named_parameters()}
        results[fast] = (out.detach(), grads, None if x.grad is None else x.grad.clone())
    (out_f, grads_f, gx_f), (out_p, grads_p, gx_p) = results[True], results[False]
    assert out_f.shape == x.shape and _rel(out_f, out_p) < RTOL
    for name, grad in grads_p.items():
        assert grad.abs().max() > 0, name
        assert _rel(grads_f[name], grad) < 1e-4, name
    assert (gx_f is None) == (not input_needs_grad)
    if input_needs_grad:
        assert _rel(gx_f, gx_p) < RTOL


def test_rein_under_bfloat16_autocast_stays_close_to_float32():
    from graspsam.modeling.adapters import Rein

    torch.manual_seed(0)
    rein = Rein(1, 16, num_tokens=5)
    with torch.no_grad():
        rein.scale.fill_(0.5)
    x = torch.randn(30, 16)
    with fast_paths(False):
        ref = rein(x, 0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = rein(x, 0)
    assert _rel(out.float(), ref) < 3e-2


@pytest.mark.parametrize("channels_last, bias", [(False, True), (True, True), (True, False)])
def test_conv_transpose_2x2_as_one_product_equals_the_layer(channels_last, bias):
    from graspsam.modeling.common import ConvTranspose2x2

    torch.manual_seed(0)
    layer = ConvTranspose2x2(6, 5)
    if not bias:
        layer.bias = None
    x = torch.randn(2, 6, 4, 7)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_(True)
    grad_out = torch.randn(2, 5, 8, 14)
    results = {}
    for fast in (True, False):
        layer.zero_grad(set_to_none=True)
        x.grad = None
        with fast_paths(fast):
            y = layer(x)
        y.backward(grad_out)
        results[fast] = [y.detach(), x.grad.clone()] + [p.grad.clone() for p in layer.parameters()]
    assert results[True][0].shape == (2, 5, 8, 14)
    for got, ref in zip(results[True], results[False], strict=True):
        assert _rel(got, ref) < RTOL
    # An explicit output size (the layer's only other call form) takes the plain layer.
    assert layer(x, output_size=[9, 15]).shape == (2, 5, 9, 15)


@pytest.mark.parametrize("strip_bytes", [1, 3000])  # 4-row strips (the minimum), and 5-row ones
def test_frozen_mbconv_in_row_strips_equals_the_whole_map(monkeypatch, strip_bytes):
    from graspsam.modeling import tiny_vit_convs

    torch.manual_seed(0)
    block = tiny_vit_convs.MBConv(6, 4.0)
    _randomise_bn(block)
    block.requires_grad_(False).eval()
    x = torch.randn(2, 6, 19, 9).contiguous(memory_format=torch.channels_last)  # 19: a short last strip
    with torch.no_grad():
        whole = block(x)
        assert block._strip_rows(x) is None  # a small map runs whole at the default strip size
        monkeypatch.setattr(tiny_vit_convs, "MBCONV_STRIP_BYTES", strip_bytes)
        rows = block._strip_rows(x)
        assert rows is not None and rows < 19
        strips = block(x)
        with fast_paths(False):
            plain = block(x)
    assert strips.shape == whole.shape
    assert _rel(strips, whole) < 1e-6 and _rel(strips, plain) < RTOL
    # Anything needing a gradient takes the whole-map path.
    assert block._strip_rows(x.clone().requires_grad_(True)) is None
    block.train()
    assert block._strip_rows(x) is None
