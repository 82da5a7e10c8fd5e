"""GraspSAM model: shapes over backbones x adapters x prompt types, batching, freezing, adapters."""

from __future__ import annotations

import copy

import pytest
import torch

from graspsam.modeling.adapters import LoRAAdapter, Rein, ReinAdapter
from graspsam.modeling.graspsam import GraspOutput, GraspSAM, GraspSAMConfig
from graspsam.modeling.registry import build_graspsam, get_graspsam_config, list_graspsam_models

BACKBONES = ("mobile_sam_tiny", "efficient_sam_tiny")
ADAPTERS = ("rein", "lora", "none")
FIELDS = ("mask", "quality", "angle_cos", "angle_sin", "width")

_CACHE: dict[tuple[str, str], GraspSAM] = {}


def tiny(backbone: str, adapter: str) -> GraspSAM:
    """A seeded tiny model, built once per (backbone, adapter) for this module; callers must not
    modify it (deep-copy first)."""
    key = (backbone, adapter)
    if key not in _CACHE:
        torch.manual_seed(0)
        _CACHE[key] = build_graspsam(f"graspsam_tiny_{adapter}", backbone=backbone).eval()
    return _CACHE[key]


def images(model: GraspSAM, b: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 3, model.img_size, model.img_size, generator=g)


def prompts(kind: str, b: int, p: int, s: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Prompt tensors of one kind for ``b`` images x ``p`` prompts at input size ``s``."""
    g = torch.Generator().manual_seed(seed)
    if kind == "point":
        return {"point_coords": torch.rand(b, p, 1, 2, generator=g) * s}
    if kind == "multipoint":
        coords = torch.rand(b, p, 4, 2, generator=g) * s
        labels = torch.tensor([1, 0, 1, -1]).expand(b, p, 4).clone()  # fg, bg, padding
        return {"point_coords": coords, "point_labels": labels}
    lo = torch.rand(b, p, 2, generator=g) * s / 2
    box = torch.cat([lo, lo + s / 3], dim=-1)
    if kind == "box":
        return {"boxes": box}
    assert kind == "mixed"
    return {"point_coords": (lo + s / 6).unsqueeze(2), "point_labels": torch.ones(b, p, 1), "boxes": box}


def test_registry_names_and_overrides() -> None:
    names = list_graspsam_models()
    for backbone in ("mobile_sam", "efficient_sam_vitt", "efficient_sam_vits", "tiny"):
        for adapter in ADAPTERS:
            assert f"graspsam_{backbone}_{adapter}" in names
    assert "graspsam_tiny_rein" not in list_graspsam_models(include_tiny=False)
    cfg = get_graspsam_config("graspsam_efficient_sam_vits_rein")
    assert (cfg.backbone, cfg.adapter, cfg.fusion_dim) == ("efficient_sam_vits", "rein", 256)
    with pytest.raises(ValueError, match="unknown GraspSAM model"):
        get_graspsam_config("graspsam_nope")
    with pytest.raises(ValueError, match="unknown GraspSAMConfig key"):
        build_graspsam("graspsam_tiny_none", not_a_field=1)
    with pytest.raises(ValueError, match="adapter must be one of"):
        GraspSAMConfig(adapter="adapterformer")
    assert GraspSAMConfig.from_dict(cfg.to_dict()) == cfg


# Saved configs of earlier versions hold these keys; each at its off value, and at one value it refuses.
REMOVED_OFF = {"early_strides": [16], "angle_bins": 0, "angle_quality": False, "mask_shape": False,
               "zoom": 0.0, "zoom_min_side": 64}
REMOVED_ON = {"early_strides": [16, 4], "angle_bins": 18, "angle_quality": True, "mask_shape": True,
              "zoom": 3.3, "zoom_min_side": True}


def test_removed_config_keys_are_dropped_at_their_off_values_and_refused_otherwise() -> None:
    cfg = get_graspsam_config("graspsam_tiny_rein")
    data = cfg.to_dict()
    assert not set(REMOVED_OFF) & set(data)
    old = GraspSAMConfig.from_dict({**data, **REMOVED_OFF, "early_strides": (16,), "zoom": 0,
                                    "zoom_min_side": 32})
    assert old == cfg and GraspSAMConfig.from_dict({**data, **REMOVED_OFF}) == cfg
    for key, value in REMOVED_ON.items():
        with pytest.raises(ValueError, match=rf"'{key}' is .*option was removed.*default_model_experiments"):
            GraspSAMConfig.from_dict({**data, key: value})
    with pytest.raises(ValueError, match="'angle_bins' is 18"):
        build_graspsam("graspsam_tiny_none", angle_bins=18)


@pytest.mark.parametrize("backbone", BACKBONES)
@pytest.mark.parametrize("adapter", ADAPTERS)
def test_shapes_for_every_prompt_kind(backbone: str, adapter: str) -> None:
    model = tiny(backbone, adapter)
    s, b, p = model.img_size, 2, 2
    assert model.output_size == s // 4
    assert model.width_scale == s / 2 and model.config.img_size == s
    with torch.no_grad():
        feats = model.encode_image(images(model, b))
        assert feats.embedding.shape[0] == b and feats.mask_features.shape == (b, 32, s // 4, s // 4)
        for kind in ("point", "multipoint", "box", "mixed"):
            out = model.decode(feats, **prompts(kind, b, p, s))
            for name in FIELDS:
                t = getattr(out, name)
                assert t.shape == (b, p, s // 4, s // 4), (kind, name, t.shape)
                assert torch.isfinite(t).all(), (kind, name)
            assert (out.quality >= 0).all() and (out.width >= 0).all()
            assert out.angle().abs().max() <= torch.pi / 2 + 1e-6


@pytest.mark.parametrize("backbone", BACKBONES)
def test_batched_prompts_equal_one_at_a_time(backbone: str) -> None:
    """Batching over images and prompts gives exactly what each (image, prompt) gives alone."""
    model = tiny(backbone, "rein")
    s, b, p = model.img_size, 2, 3
    x = images(model, b, seed=1)
    pr = prompts("multipoint", b, p, s, seed=2)
    with torch.no_grad():
        batched = model(x, **pr)
        for i in range(b):
            feats = model.encode_image(x[i : i + 1])
            for j in range(p):
                single = model.decode(feats, **{k: v[i : i + 1, j : j + 1] for k, v in pr.items()})
                for name in FIELDS:
                    torch.testing.assert_close(
                        getattr(batched, name)[i, j], getattr(single, name)[0, 0], atol=1e-4, rtol=1e-4
                    )
        # Different prompts on one image give different outputs (the prompt is not ignored).
        assert not torch.allclose(batched.mask[0, 0], batched.mask[0, 1])


def test_forward_is_decode_of_encode() -> None:
    model = tiny("efficient_sam_tiny", "lora")
    x = images(model, 1)
    pr = prompts("box", 1, 1, model.img_size)
    with torch.no_grad():
        a = model(x, **pr)
        b = model.decode(model.encode_image(x), **pr)
    assert isinstance(a, GraspOutput)
    for name in FIELDS:
        assert torch.equal(getattr(a, name), getattr(b, name))


def test_trainable_parameters_are_adapter_and_decoder_only() -> None:
    for adapter in ADAPTERS:
        model = tiny("mobile_sam_tiny", adapter)
        names = [n for n, _ in model.trainable_parameters()]
        assert names and all(n.startswith(("adapter.", "decoder.")) for n in names), adapter
        assert not any(p.requires_grad for p in model.sam.parameters())
        assert (model.adapter is None) == (adapter == "none")
        if model.adapter is not None:
            assert all(p.requires_grad for p in model.adapter.parameters())


@pytest.mark.parametrize("backbone", BACKBONES)
@pytest.mark.parametrize("adapter", ADAPTERS)
def test_gradients_reach_exactly_the_trainable_parameters(backbone: str, adapter: str) -> None:
    model = copy.deepcopy(tiny(backbone, adapter)).train()
    if adapter == "lora":
        # LoRA's B starts at zero, which makes A's gradient exactly zero; move B off zero first.
        with torch.no_grad():
            for layer in model.adapter.layers:
                layer.lora_b.weight.normal_(0, 0.02, generator=torch.Generator().manual_seed(0))
    out = model(images(model, 1), **prompts("mixed", 1, 2, model.img_size))
    loss = sum(getattr(out, name).square().mean() for name in FIELDS)
    loss.backward()
    for name, param in model.named_parameters():
        if param.requires_grad:
            assert param.grad is not None, f"no gradient reached trainable {name}"
            assert param.grad.abs().sum() > 0, f"zero gradient at trainable {name}"
        else:
            assert param.grad is None, f"gradient reached frozen {name}"


def test_sam_bit_identical_after_optimizer_step_and_batchnorm_frozen() -> None:
    """Even an optimiser given *all* parameters (weight decay on) leaves SAM bit-identical, and
    TinyViT's BatchNorm running statistics do not move in train mode."""
    model = copy.deepcopy(tiny("mobile_sam_tiny", "rein")).train()
    assert not model.sam.training and not any(m.training for m in model.sam.modules())
    assert model.decoder.training and model.adapter.training
    bn = [m for m in model.sam.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bn, "the tiny TinyViT should contain BatchNorm layers"
    before = {k: v.clone() for k, v in model.sam.state_dict().items()}
    trainable_before = {n: p.detach().clone() for n, p in model.trainable_parameters()}
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.1)
    for step in range(2):
        out = model(images(model, 1, seed=step), **prompts("point", 1, 1, model.img_size))
        loss = sum(getattr(out, name).square().mean() for name in FIELDS)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = model.sam.state_dict()
    assert before.keys() == after.keys()
    for k, v in before.items():
        assert torch.equal(v, after[k]), f"frozen SAM tensor {k} changed"
    changed = [n for n, p in model.trainable_parameters() if not torch.equal(p, trainable_before[n])]
    assert len(changed) == len(trainable_before)


def test_state_dict_keeps_official_sam_keys() -> None:
    """Adapters hook the encoder: SAM's keys are the plain backbone's keys under ``sam.``."""
    from graspsam.modeling.backbones import build_sam

    for backbone in BACKBONES:
        plain = set(build_sam(backbone).state_dict())
        for adapter in ADAPTERS:
            keys = set(tiny(backbone, adapter).state_dict())
            sam_keys = {k[len("sam.") :] for k in keys if k.startswith("sam.")}
            assert sam_keys == plain, (backbone, adapter)
            assert all(k.startswith(("sam.", "adapter.", "decoder.")) for k in keys)


def test_adapters_change_the_encoder_and_detach_restores_it() -> None:
    for backbone in BACKBONES:
        x = images(tiny(backbone, "none"), 1)
        with torch.no_grad():
            base, _ = tiny(backbone, "none").sam.image_encoder(x)
        for adapter in ("rein", "lora"):
            model = copy.deepcopy(tiny(backbone, adapter))
            with torch.no_grad():
                if adapter == "rein":
                    for r in model.adapter.reins:
                        r.scale.fill_(1.0)
                else:
                    for layer in model.adapter.layers:
                        layer.lora_b.weight.fill_(0.05)
                adapted, _ = model.sam.image_encoder(x)
                model.adapter.detach()
                restored, _ = model.sam.image_encoder(x)
            # The tiny models share seed 0, so their SAM weights are the same random draw.
            assert torch.equal(restored, base), (backbone, adapter)
            assert (adapted - base).abs().max() > 1e-3, (backbone, adapter)


def test_deepcopy_runs_the_copied_adapter() -> None:
    original = tiny("efficient_sam_tiny", "rein")
    clone = copy.deepcopy(original)
    with torch.no_grad():
        for r in clone.adapter.reins:
            r.scale.fill_(5.0)
        x = images(original, 1)
        a, _ = original.sam.image_encoder(x)
        b, _ = clone.sam.image_encoder(x)
        c, _ = copy.deepcopy(original).sam.image_encoder(x)
    assert not torch.allclose(a, b)
    assert torch.equal(a, c)


def test_efficient_sam_early_feature_is_taken_before_the_adapter() -> None:
    """As in the official code, EfficientSAM's interm[0] is the frozen block-0 output."""
    model = copy.deepcopy(tiny("efficient_sam_tiny", "rein"))
    with torch.no_grad():
        for r in model.adapter.reins:
            r.scale.fill_(1.0)
        x = images(model, 1)
        feats = model.encode_image(x)
        plain = tiny("efficient_sam_tiny", "none").encode_image(x)
    assert torch.equal(feats.interm[0], plain.interm[0])
    assert not torch.allclose(feats.embedding, plain.embedding)


def test_rein_matches_its_formula() -> None:
    torch.manual_seed(0)
    for rank in (None, 3):
        rein = Rein(num_layers=2, dim=8, num_tokens=5, rank=rank)
        with torch.no_grad():
            rein.scale.fill_(0.5)
        f = torch.randn(2, 7, 8)
        t = (
            rein.learnable_tokens[1]
            if rank is None
            else rein.learnable_tokens_a[1] @ rein.learnable_tokens_b[1]
        )
        attn = torch.softmax(f @ t.T / 8**0.5, dim=-1)
        delta = attn[..., 1:] @ rein.mlp_token2feat(t[1:])
        expected = f + 0.5 * rein.mlp_delta_f(delta + f)
        torch.testing.assert_close(rein(f, 1), expected)
    with pytest.raises(ValueError, match="num_tokens >= 2"):
        Rein(1, 8, num_tokens=1)


def test_full_size_adapter_and_decoder_parameter_counts() -> None:
    """Counts at the real widths, against the notes' measurements of the official modules minus
    the parameters that never train (Rein's transform/merge, the header's fusion conv)."""
    from graspsam.modeling.grasp_decoder import GraspDecoder

    def n(m: torch.nn.Module) -> int:
        return sum(p.numel() for p in m.parameters())

    assert n(Rein(12, 192, 100)) == 550_785 - 246_272  # EfficientSAM ViT-t, full rank
    assert n(Rein(12, 384, 100)) == 1_051_905 - 295_424  # ViT-s with 384-wide tokens
    tinyvit = sum(n(Rein(layers, dim, 100, rank=16)) for layers, dim in ((2, 128), (6, 160), (2, 320)))
    assert tinyvit == 1_082_691 - 747_008
    assert n(GraspDecoder(160, 128)) == 1_119_846 - 2
    assert n(GraspDecoder(192, 128)) == 1_152_614 - 2
    assert n(GraspDecoder(384, 256)) == 1_775_974 - 2


def test_adapter_sites() -> None:
    eff = tiny("efficient_sam_tiny", "rein").adapter
    mob = tiny("mobile_sam_tiny", "rein").adapter
    assert isinstance(eff, ReinAdapter) and isinstance(mob, ReinAdapter)
    assert len(eff.reins) == 1 and eff.reins[0].rank is None  # full-rank tokens on EfficientSAM
    assert all(site.startswith("blocks.") for site in eff.sites[0])
    assert len(mob.reins) >= 2 and all(r.rank == 4 for r in mob.reins)  # low-rank, per width
    assert all(s.startswith("layers.") and not s.startswith("layers.0.") for g in mob.sites for s in g)
    lora = tiny("mobile_sam_tiny", "lora").adapter
    assert isinstance(lora, LoRAAdapter) and all(s.endswith("attn.qkv") for s in lora.sites)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({}, "a prompt is required"),
        ({"point_coords": torch.zeros(1, 2, 2)}, r"point_coords must be \[B=1, P, N, 2\]"),
        ({"point_coords": torch.zeros(2, 1, 1, 2)}, r"point_coords must be \[B=1"),
        (
            {"point_coords": torch.zeros(1, 1, 2, 2), "point_labels": torch.ones(1, 1, 3)},
            "point_labels must be",
        ),
        (
            {"point_coords": torch.zeros(1, 1, 1, 2), "point_labels": torch.full((1, 1, 1), 2)},
            "point_labels must be 1",
        ),
        ({"point_coords": torch.zeros(1, 1, 1, 2), "point_labels": -torch.ones(1, 1, 1)}, "only padding"),
        ({"point_coords": torch.full((1, 1, 1, 2), float("nan"))}, "NaN"),
        ({"boxes": torch.tensor([[[5.0, 5, 1, 9]]])}, "x_max >= x_min"),
        ({"boxes": torch.zeros(1, 4)}, r"boxes must be \[B=1, P, 4\]"),
        ({"point_coords": torch.zeros(1, 2, 1, 2), "boxes": torch.zeros(1, 1, 4)}, "P=2"),
    ],
)
def test_bad_prompts_raise_clear_errors(kwargs: dict, message: str) -> None:
    model = tiny("efficient_sam_tiny", "none")
    feats = model.encode_image(images(model, 1))
    with pytest.raises(ValueError, match=message):
        model.decode(feats, **kwargs)


def test_bad_images_raise() -> None:
    model = tiny("efficient_sam_tiny", "none")
    with pytest.raises(ValueError, match=r"images must be \[B, 3"):
        model.encode_image(torch.zeros(1, 3, model.img_size + 16, model.img_size))


@pytest.mark.parametrize("backbone", ["mobile_sam", "efficient_sam_vitt", "efficient_sam_vits"])
@pytest.mark.parametrize("adapter", ADAPTERS)
def test_full_size_sam_keys_are_the_official_checkpoint_keys(
    reference_dir, backbone: str, adapter: str
) -> None:
    """With any adapter, ``sam.*`` holds exactly the official file's keys and shapes (meta build)."""
    rows = (reference_dir / "checkpoint_keys" / f"{backbone}.tsv").read_text().splitlines()
    official = {key: shape for key, shape, _ in (r.split("\t") for r in rows if r.strip())}
    with torch.device("meta"):
        model = build_graspsam(f"graspsam_{backbone}_{adapter}")
    ours = {
        k[len("sam.") :]: str(tuple(v.shape)) for k, v in model.state_dict().items() if k.startswith("sam.")
    }
    assert ours == official


@pytest.mark.parametrize("backbone", BACKBONES)
def test_gs_block_fuses_the_encoders_interm0_with_the_embedding(backbone: str) -> None:
    """The paper's G.S. block: ``F_grasp = embedding_encoder_grasp(E) + compress_vit_feat_g(V)`` with
    ``V`` the encoder's ``interm[0]`` at S/16, and every one of its weights trains."""
    torch.manual_seed(0)
    model = build_graspsam("graspsam_tiny_none", backbone=backbone)
    x = images(model, 1)
    with torch.no_grad():
        embedding, early = model.encode_backbone(x)
        _, interm = model.sam.image_encoder(x)
        feats = model.complete_backbone_features(embedding, early)
        dec = model.decoder
        expected = dec.embedding_encoder_grasp(embedding) + dec.compress_vit_feat_g(early)
    assert torch.equal(early, interm[0].permute(0, 3, 1, 2))
    assert early.shape[-1] == model.img_size // 16
    assert len(feats.interm) == 1 and torch.equal(feats.interm[0], interm[0])
    assert torch.allclose(feats.grasp_features, expected, atol=1e-6)
    out = model(x, **prompts("box", 1, 2, model.img_size))
    out.width.sum().backward()
    grads = [p.grad for n, p in model.decoder.named_parameters() if n.startswith("compress_vit_feat_g")]
    assert grads and all(g is not None and g.abs().sum() > 0 for g in grads)
    with pytest.raises(ValueError, match="early feature must be"):
        dec.image_features(embedding, early[:, :, :-1])
