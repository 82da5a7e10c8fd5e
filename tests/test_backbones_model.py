"""Behaviour of the backbone modules on the tiny configurations (fast, random weights)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from graspsam.modeling import Transform, build_sam
from graspsam.modeling.efficient_vit import resize_abs_pos
from graspsam.modeling.mask_decoder import EfficientSamMaskDecoder
from graspsam.modeling.tiny_vit import TinyViTBlock, relative_bias_index
from graspsam.structures.prompts import PromptError


@pytest.fixture(scope="module")
def msam():
    return build_sam("mobile_sam_tiny").eval()


@pytest.fixture(scope="module")
def esam():
    return build_sam("efficient_sam_tiny").eval()


def randomise(module: torch.nn.Module, seed: int = 0) -> None:
    """Non-trivial values everywhere (fresh init has zero biases/embeddings that hide bugs)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for k, v in module.state_dict().items():
            if v.is_floating_point():
                v.add_(torch.randn(v.shape, generator=g) * 0.05)
                if k.endswith("running_var"):
                    v.abs_().add_(0.5)


# ----------------------------------------------------------------------------- encoders


@pytest.mark.parametrize(
    ("name", "cv", "n_interm"), [("mobile_sam_tiny", 48, 1), ("efficient_sam_tiny", 32, 2)]
)
def test_image_encoder_contract(name, cv, n_interm):
    sam = build_sam(name).eval()
    x = torch.randn(2, 3, 128, 128, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        emb, interm = sam.image_encoder(x)
    assert emb.shape == (2, 256, 8, 8)
    assert len(interm) == n_interm and all(t.shape == (2, 8, 8, cv) for t in interm)
    assert sam.image_encoder.interm_dim == cv
    with pytest.raises(ValueError, match=r"expected input \[B, 3, 128, 128\]"):
        sam.image_encoder(torch.zeros(1, 3, 64, 64))


def test_relative_bias_index_first_seen_order():
    idx, n = relative_bias_index(2)
    # positions (0,0),(0,1),(1,0),(1,1): offsets (0,0)=0, (0,1)=1, (1,0)=2, (1,1)=3
    assert n == 4
    assert idx.tolist() == [[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]]
    for ws in (7, 14):
        idx, n = relative_bias_index(ws)
        assert n == ws * ws and idx.shape == (ws * ws, ws * ws) and torch.equal(idx, idx.T)


def test_tinyvit_window_partition_with_padding_matches_per_window_attention():
    torch.manual_seed(0)
    block = TinyViTBlock(
        dim=8, resolution=9, num_heads=2, window_size=7, mlp_ratio=2.0, local_conv_size=3
    ).eval()
    randomise(block)
    x = torch.randn(1, 81, 8)
    with torch.no_grad():
        out = block._window_attention(x)
        grid = F.pad(x.view(1, 9, 9, 8), (0, 0, 0, 5, 0, 5))  # zero pad to 14 x 14
        expected = torch.zeros(1, 14, 14, 8)
        for i in range(2):
            for j in range(2):
                win = grid[:, 7 * i : 7 * i + 7, 7 * j : 7 * j + 7].reshape(1, 49, 8)
                expected[:, 7 * i : 7 * i + 7, 7 * j : 7 * j + 7] = block.attn(win).view(1, 7, 7, 8)
    torch.testing.assert_close(out, expected[:, :9, :9].reshape(1, 81, 8))


def test_tinyvit_bias_changes_output_and_is_relative():
    torch.manual_seed(0)
    block = TinyViTBlock(
        dim=8, resolution=7, num_heads=2, window_size=7, mlp_ratio=2.0, local_conv_size=3
    ).eval()
    x = torch.randn(1, 49, 8)
    with torch.no_grad():
        a = block.attn(x)
        block.attn.attention_biases.normal_()
        b = block.attn(x)
    assert not torch.allclose(a, b)


def test_efficient_vit_drops_cls_position_and_resizes_bicubic(esam):
    enc = esam.image_encoder
    x = torch.randn(1, 3, 128, 128, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        enc.pos_embed.normal_()
        e1, _ = enc(x)
        enc.pos_embed[:, 0].add_(10.0)  # the cls slot must not matter
        e2, _ = enc(x)
        enc.pos_embed[:, 1].add_(1.0)  # a grid slot must
        e3, _ = enc(x)
    torch.testing.assert_close(e1, e2)
    assert not torch.allclose(e2, e3)
    pos = torch.randn(1, 17, 4)
    grid = pos[:, 1:].reshape(1, 4, 4, 4).permute(0, 3, 1, 2)
    expected = F.interpolate(grid, size=(8, 8), mode="bicubic", align_corners=False).permute(0, 2, 3, 1)
    torch.testing.assert_close(resize_abs_pos(pos, 8), expected)
    torch.testing.assert_close(resize_abs_pos(pos, 4), pos[:, 1:].reshape(1, 4, 4, 4))


# ----------------------------------------------------------------------------- prompt encoders


def test_sam_prompt_encoder_tokens(msam):
    pe = msam.prompt_encoder
    coords = torch.tensor([[[10.0, 20.0], [50.0, 60.0]]])
    labels = torch.tensor([[1, 0]])
    with torch.no_grad():
        sparse, dense = pe(points=(coords, labels))
        assert sparse.shape == (1, 3, 256)  # 2 points + SAM's padding point
        torch.testing.assert_close(sparse[0, 2], pe.not_a_point_embed.weight[0])  # PE zeroed on padding
        fourier = pe.pe_layer.forward_with_coords(coords + 0.5, (128, 128))  # +0.5: pixel centres
        torch.testing.assert_close(sparse[0, 0], fourier[0, 0] + pe.point_embeddings[1].weight[0])
        torch.testing.assert_close(sparse[0, 1], fourier[0, 1] + pe.point_embeddings[0].weight[0])
        assert dense.shape == (1, 256, 8, 8)
        torch.testing.assert_close(dense[0, :, 3, 5], pe.no_mask_embed.weight[0])
        box = torch.tensor([[5.0, 6.0, 70.0, 80.0]])
        sparse_b, _ = pe(points=(coords, labels), boxes=box)
        assert sparse_b.shape == (1, 4, 256)  # no padding point when a box is given
        corners = pe.pe_layer.forward_with_coords(box.view(1, 2, 2) + 0.5, (128, 128))
        torch.testing.assert_close(sparse_b[0, 3], corners[0, 1] + pe.point_embeddings[3].weight[0])
        assert pe.get_dense_pe().shape == (1, 256, 8, 8)
    with pytest.raises(PromptError, match=r"labels \[2\] not supported"):
        pe(points=(coords, torch.tensor([[1, 2]])))
    with pytest.raises(PromptError, match="batch size"):
        pe(points=(coords, labels), boxes=torch.zeros(2, 4))


def test_efficient_sam_prompt_encoder_labels(esam):
    pe = esam.prompt_encoder
    coords = torch.tensor([[[10.0, 20.0], [50.0, 60.0], [0.0, 0.0]]])
    with torch.no_grad():
        sparse, dense = pe(points=(coords, torch.tensor([[1, 0, -1]])))
        assert dense is None and sparse.shape == (1, 3, 256)  # no padding point added
        fourier = pe.pe_layer.forward_with_coords(coords + 0.5, (128, 128))
        torch.testing.assert_close(sparse[0, 0], fourier[0, 0] + pe.point_embeddings.weight[0])
        torch.testing.assert_close(sparse[0, 1], fourier[0, 1])  # label 0: PE only, no negative embedding
        torch.testing.assert_close(sparse[0, 2], fourier[0, 2] + pe.invalid_points.weight[0])  # PE kept
        box = torch.tensor([[5.0, 6.0, 70.0, 80.0]])
        as_box, _ = pe(boxes=box)
        as_points, _ = pe(points=(box.view(1, 2, 2), torch.tensor([[2, 3]])))
        torch.testing.assert_close(as_box, as_points)
    with pytest.raises(PromptError, match="no mask prompt"):
        pe(points=(coords, torch.ones(1, 3)), masks=torch.zeros(1, 1, 32, 32))
    with pytest.raises(PromptError, match="at least one"):
        pe()


# ----------------------------------------------------------------------------- decoders


@pytest.mark.parametrize("name", ["mobile_sam_tiny", "efficient_sam_tiny"])
def test_mask_decoder_contract(name):
    sam = build_sam(name).eval()
    dec = sam.mask_decoder
    for attr in (
        "transformer",
        "iou_token",
        "mask_tokens",
        "output_upscaling",
        "output_hypernetworks_mlps",
        "iou_prediction_head",
    ):
        assert hasattr(dec, attr)
    assert dec.num_mask_tokens == 4 and dec.mask_tokens.weight.shape == (4, 256)
    with torch.no_grad():
        assert dec.output_upscaling(torch.randn(2, 256, 8, 8)).shape == (2, 32, 32, 32)
        emb = torch.randn(1, 256, 8, 8)
        pts = (torch.rand(3, 2, 2) * 128, torch.ones(3, 2, dtype=torch.long))
        m1, i1 = sam.predict_masks(emb, pts)  # one image, three prompts
        m3, i3 = sam.predict_masks(emb, pts, multimask_output=True)
        full, iou_all = (
            dec.predict_masks(emb, sam.prompt_encoder.get_dense_pe(), *sam.prompt_encoder(points=pts))
            if sam.family == "mobile_sam"
            else (None, None)
        )
    assert m1.shape == (3, 1, 32, 32) and i1.shape == (3, 1)
    assert m3.shape == (3, 3, 32, 32) and i3.shape == (3, 3)
    if full is not None:  # single-mask output is token 0, multimask tokens 1..3
        torch.testing.assert_close(full[:, :1], m1)
        torch.testing.assert_close(full[:, 1:], m3)
        torch.testing.assert_close(iou_all[:, 1:], i3)


def test_efficient_sam_upscaling_keeps_official_keys(esam):
    dec = esam.mask_decoder
    assert isinstance(dec, EfficientSamMaskDecoder)
    keys = [k for k in esam.state_dict() if "upscaling" in k]
    assert keys and all(k.startswith("mask_decoder.final_output_upscaling_layers.") for k in keys)
    ups_params = {id(p) for p in dec.output_upscaling.parameters()}
    assert ups_params == {id(p) for p in dec.final_output_upscaling_layers.parameters()}
    assert isinstance(dec.final_output_upscaling_layers[0][1], torch.nn.GroupNorm)


def test_transformer_styles_differ():
    """Same weights, the two official two-way-transformer flavours give different outputs."""
    from graspsam.modeling.transformer import TwoWayTransformer

    torch.manual_seed(0)
    a = TwoWayTransformer(2, 32, 4, 64, activation=torch.nn.GELU, style="sam")
    b = TwoWayTransformer(2, 32, 4, 64, activation=torch.nn.GELU, style="efficient_sam")
    randomise(a)
    sd = a.state_dict()
    remap = {}
    for k, v in sd.items():
        k2 = k.replace("mlp.lin1", "mlp.layers.0.0").replace("mlp.lin2", "mlp.fc")
        remap[k2] = v
    b.load_state_dict(remap, strict=True)
    img, pe, tok = torch.randn(1, 32, 4, 4), torch.randn(1, 32, 4, 4), torch.randn(1, 5, 32)
    with torch.no_grad():
        qa, ka = a(img, pe, tok)
        qb, _ = b(img, pe, tok)
    assert qa.shape == qb.shape == (1, 5, 32) and ka.shape == (1, 16, 32)
    assert not torch.allclose(qa, qb)


def test_efficient_sam_pads_points_to_six(esam):
    emb = torch.randn(1, 256, 8, 8, generator=torch.Generator().manual_seed(0))
    pts = (torch.tensor([[[30.0, 40.0]]]), torch.tensor([[1]]))
    padded = (torch.tensor([[[30.0, 40.0]] + [[-1.0, -1.0]] * 5]), torch.tensor([[1, -1, -1, -1, -1, -1]]))
    with torch.no_grad():
        a, ia = esam.predict_masks(emb, pts)
        b, ib = esam.predict_masks(emb, padded, pad_points=False)
        c, _ = esam.predict_masks(emb, pts, pad_points=False)
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(ia, ib)
    assert not torch.allclose(a, c)


# ----------------------------------------------------------------------------- preprocessing


def test_mobile_sam_preprocess_resize_longest_and_pad(msam):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (300, 200, 3), dtype=np.uint8)
    x, tf = msam.preprocess(img)
    assert x.shape == (1, 3, 128, 128) and x.dtype == torch.float32
    assert tf.mode == "resize_longest" and tf.input_size == (128, int(200 * 128 / 300 + 0.5))  # (128, 85)
    h, w = tf.input_size
    resized = np.asarray(Image.fromarray(img).resize((w, h), Image.BILINEAR)).astype(np.float32)
    mean, std = np.array([123.675, 116.28, 103.53]), np.array([58.395, 57.12, 57.375])
    expected = ((resized - mean) / std).transpose(2, 0, 1)
    np.testing.assert_allclose(x[0, :, :h, :w].numpy(), expected, rtol=1e-5, atol=1e-5)
    assert torch.count_nonzero(x[0, :, :, w:]) == 0 and torch.count_nonzero(x[0, :, h:, :]) == 0
    np.testing.assert_allclose(tf.apply_coords([[200.0, 300.0]]), [[85.0, 128.0]])


def test_efficient_sam_preprocess_stretches(esam):
    img = np.random.default_rng(1).integers(0, 256, (60, 90, 3), dtype=np.uint8)
    x, tf = esam.preprocess(img)
    t = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0
    t = F.interpolate(t, (128, 128), mode="bilinear", align_corners=False)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    torch.testing.assert_close(x, (t - mean) / std)
    assert tf.mode == "stretch" and tf.input_size == (128, 128)
    np.testing.assert_allclose(tf.apply_boxes([0.0, 0.0, 90.0, 60.0]), [0.0, 0.0, 128.0, 128.0])


@pytest.mark.parametrize("mode", ["resize_longest", "stretch"])
def test_transform_round_trip(mode):
    tf = Transform((480, 640), 1024, mode)
    pts = np.array([[0.0, 0.0], [639.0, 479.0], [123.4, 56.7]])
    np.testing.assert_allclose(tf.inverse_coords(tf.apply_coords(pts)), pts, rtol=1e-12)
    boxes = np.array([[10.0, 20.0, 300.0, 400.0]])
    np.testing.assert_allclose(tf.inverse_boxes(tf.apply_boxes(boxes)), boxes, rtol=1e-12)
    assert tf.to_dict()["mode"] == mode


def test_preprocess_rejects_bad_images(msam):
    with pytest.raises(ValueError, match="uint8"):
        msam.preprocess(np.zeros((10, 10, 3), dtype=np.float32))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        msam.preprocess(np.zeros((10, 10), dtype=np.uint8))


@pytest.mark.parametrize("name", ["mobile_sam_tiny", "efficient_sam_tiny"])
def test_predict_returns_masks_at_original_size(name):
    sam = build_sam(name).eval()
    img = np.random.default_rng(2).integers(0, 256, (90, 120, 3), dtype=np.uint8)
    masks, iou, low = sam.predict(img, point_coords=[[60, 45]], point_labels=[1], box=[10, 10, 100, 80])
    assert masks.shape == (3, 90, 120) and masks.dtype == bool
    assert iou.shape == (3,) and low.shape == (3, 32, 32)
    masks1, _, _ = sam.predict(img, point_coords=[[60, 45]], point_labels=[1], multimask_output=False)
    assert masks1.shape == (1, 90, 120)
    with pytest.raises(PromptError):
        sam.predict(img)


# ----------------------------------------------------------------------------- building


def test_build_is_seeded_and_leaves_global_rng_alone():
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a = build_sam("efficient_sam_tiny", seed=5).state_dict()
    after = torch.rand(1)
    assert torch.equal(before, after)
    b = build_sam("efficient_sam_tiny", seed=5).state_dict()
    c = build_sam("efficient_sam_tiny", seed=6).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_build_errors_name_the_problem():
    with pytest.raises(ValueError, match=r"unknown backbone 'nope'.*mobile_sam"):
        build_sam("nope")
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['widht'\]"):
        build_sam("mobile_sam_tiny", widht=3)


def test_overrides_and_families(msam, esam):
    assert msam.family == "mobile_sam" and esam.family == "efficient_sam"
    assert msam.img_size == esam.img_size == 128
    sam = build_sam("efficient_sam_tiny", img_size=256)
    assert sam.img_size == 256 and sam.prompt_encoder.get_dense_pe().shape == (1, 256, 16, 16)
