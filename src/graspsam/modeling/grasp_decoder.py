"""The trainable part of GraspSAM's decoder: learnable tokens, G.S. fusion blocks and grasp heads.

The frozen SAM mask decoder (two-way transformer, IoU/mask tokens, ``output_upscaling``) is *not*
owned here: it is passed to :meth:`GraspDecoder.forward`, so its weights are registered once, under
the SAM model (the official code registers them twice and so counts them twice).

Data flow for ``K = B * P`` (image, prompt) pairs at input size S (``h = S/16``, ``H = S/4``)::

    image-only, once per image (``image_features``):
      F_mask  = embedding_encoder_mask(E)  + compress_vit_feat(V)      [B, 32, H, H]
      F_grasp = embedding_encoder_grasp(E) + compress_vit_feat_g(V)    [B, 32, H, H]
    per prompt (``forward``):
      tokens  = [iou, sam_mask x4, hq, grasp x4] ++ sparse prompt tokens
      hs, src = sam_transformer(E (+ dense), pe, tokens)
      U_sam   = sam_output_upscaling(src)                              [K, 32, H, H]
      U_mask  = embedding_maskfeature(U_sam)  + F_mask                  (G.S. block, mask branch)
      U_grasp = embedding_graspfeature(U_sam) + F_grasp                 (G.S. block, grasp branch)
      mask    = hf_mlp(hs[hq]) . U_mask                                [K, 1, H, H] logits
      G       = grasp_mlp_i(hs[grasp_i]) . U_grasp                     [K, 4, H, H]
      quality, width, cos 2t, sin 2t = GraspHeader(G)

``E`` is the SAM image embedding ``[B, 256, h, h]`` and ``V`` the early encoder feature
``[B, Cv, h, h]`` (TinyViT stage-1 output, or ViT block-0 output). Grasp channels are ordered
(quality, width, cos, sin) as in the official code. Module names follow the official code.

``angle_bins = A`` (not in the paper; 0 is the paper's decoder) adds one angle token whose MLP gives
``A`` vectors: ``L = angle_mlp(hs[angle]) . U_grasp`` ``[K, A, H, H]`` are logits over ``A`` equal bins of
the grasp angle in ``[-pi/2, pi/2)``, and ``angle_cos``/``angle_sin`` become the unit vector of the
most likely bin refined by its two neighbours (:func:`angle_from_bins`); the regression channels
(grasp tokens 2 and 3) are then unused, their MLPs and gains frozen. Why: where an object's valid
grasps take two angles (a cube's two faces, an object's short axis and a wide grasp along it), a
regression of (cos 2t, sin 2t) learns their mean, an angle neither grasp had; a classifier keeps
both modes and the decoder takes one of them.

``angle_quality`` (with ``angle_bins = A``; not in the paper) makes the bins per-angle grasps: a second
MLP on the angle token gives A more vectors, and ``L_a`` (sigmoid) is the quality of a grasp at that
pixel *and angle bin*, ``W_a`` (ReLU) its opening. ``quality = max_a sigmoid(L_a)``, the angle is
that bin's (refined by its neighbours) and the width that bin's ``W_a``; the regressed quality,
width and angle channels are then unused (frozen). Why: the bins of ``angle_bins`` alone are trained
as one distribution per pixel against the one angle the target maps keep, while many pixels are
covered by valid grasps at several angles (a cube's two faces; an object's short axis and a wide
grasp along it): per-angle targets are the set of valid angles, a deterministic function of the
labels, and the ranking then picks a (pixel, angle) pair with its own opening, not a pixel whose
angle and opening are averaged over its grasps.

``mask_shape`` (not in the paper; off in it) adds the prompt's own predicted mask to the grasp
branch: ``U_grasp += mask_shape_net(sigmoid(mask))``, a dilated-convolution stack (receptive field 29
cells at S/4, ~116 input pixels) over the detached mask, so every grasp pixel sees the object's
outline around it. Why: at a small input an object spans ~3 cells of the 16 x 16 embedding, too few
to tell its orientation from, while the S/4 mask draws it; closing across the mask's minor axis
alone scores 98 % on the single-object test set against the angle head's 94
(``docs/default_model.md``). The mask is detached: the grasp loss does not reshape the mask.

``early_strides`` picks the early features (not in the paper unless ``(16,)``): 16 is ``V``; 4 is
TinyViT's convolutional stage-0 output ``V4 [B, Cv4, H, H]``, already at the maps' resolution, added
through same-resolution projections ``compress_stage0_feat*`` (``(16, 4)``: both are added). At a
small input (256 px: a 16 x 16 embedding, ~3 cells across a tabletop object) the S/16 feature holds
little detail to place a grasp with, and the S/4 one has about as many cells per object as the
paper's S/16 feature has at 1024 px.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from .common import ConvTranspose2x2, LayerNorm2d, SamMLP
from .fast_paths import fast_paths_enabled

NUM_GRASP_TOKENS = 4
GRASP_CHANNELS = ("quality", "width", "angle_cos", "angle_sin")


def _upscale4(in_dim: int, mid_dim: int, out_dim: int = 32) -> nn.Sequential:
    """x4 upsampling: ConvT(2, 2) -> LN2d -> GELU -> ConvT(2, 2)."""
    return nn.Sequential(
        ConvTranspose2x2(in_dim, mid_dim),
        LayerNorm2d(mid_dim),
        nn.GELU(),
        ConvTranspose2x2(mid_dim, out_dim),
    )


def _project(in_dim: int, mid_dim: int, out_dim: int = 32) -> nn.Sequential:
    """Same-resolution counterpart of :func:`_upscale4`: Conv3 -> LN2d -> GELU -> Conv1."""
    return nn.Sequential(
        nn.Conv2d(in_dim, mid_dim, 3, padding=1),
        LayerNorm2d(mid_dim),
        nn.GELU(),
        nn.Conv2d(mid_dim, out_dim, 1),
    )


EARLY_STRIDES = (16, 4)


def check_angle_bins(bins: int) -> int:
    """``bins`` if it is 0 (the paper's angle regression) or at least 4, else a ValueError."""
    if isinstance(bins, bool) or not isinstance(bins, int) or not (bins == 0 or bins >= 4):
        raise ValueError(f"angle_bins must be 0 (regress cos 2t, sin 2t as the paper) or an integer >= 4, "
                         f"got {bins!r}")
    return bins


def check_angle_quality(angle_quality: bool, bins: int) -> bool:
    """``angle_quality`` if it is a bool that ``bins`` allows (the per-angle qualities live on the bins),
    else a ValueError."""
    if not isinstance(angle_quality, bool):
        raise ValueError(f"angle_quality must be true or false, got {angle_quality!r}")
    if angle_quality and not bins:
        raise ValueError("angle_quality needs angle_bins >= 4 (the per-angle qualities live on the bins), "
                         "e.g. angle_bins=18")
    return angle_quality


def angle_bin_centers(bins: int, device: torch.device | None = None) -> torch.Tensor:
    """Centres of ``bins`` equal bins over ``[-pi/2, pi/2)``: ``-pi/2 + (k + 0.5) * pi / bins``."""
    k = torch.arange(bins, device=device, dtype=torch.float32)
    return -torch.pi / 2 + (k + 0.5) * torch.pi / bins


def angle_from_bins(logits: torch.Tensor, multilabel: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """``(cos 2t, sin 2t)`` of the angle the bin logits ``[..., A, H, W]`` pick (dim -3 is the bins).

    The most likely bin and its two circular neighbours, weighted by their probabilities, averaged as
    doubled-angle unit vectors: sub-bin precision without the averaging over distant modes that a
    mean over all bins would bring back. Returns unit vectors ``[..., H, W]`` each. ``multilabel``:
    the bins are independent per-angle grasp qualities (sigmoid), not one distribution (softmax).
    """
    bins = logits.shape[-3]
    probs = logits.float().sigmoid() if multilabel else logits.float().softmax(dim=-3)
    top = probs.argmax(dim=-3, keepdim=True)
    idx = torch.arange(bins, device=logits.device).view(*([1] * (logits.ndim - 3)), bins, 1, 1)
    near = (idx - top).remainder(bins)
    weight = probs * ((near <= 1) | (near == bins - 1)).to(probs.dtype)
    theta = angle_bin_centers(bins, logits.device).view(bins, 1, 1)
    c = (weight * torch.cos(2 * theta)).sum(-3)
    s = (weight * torch.sin(2 * theta)).sum(-3)
    norm = torch.sqrt(c * c + s * s).clamp_min(1e-12)
    return (c / norm).to(logits.dtype), (s / norm).to(logits.dtype)


def check_early_strides(strides: Sequence[int]) -> tuple[int, ...]:
    """``strides`` as the canonical tuple (S/16 first), or a ValueError naming what is wrong."""
    values = tuple(strides)
    if not values or len(set(values)) != len(values) or any(v not in EARLY_STRIDES for v in values):
        raise ValueError(f"early_strides must be distinct values of {EARLY_STRIDES}, e.g. (16,) or "
                         f"(16, 4); got {strides!r}")
    return tuple(v for v in EARLY_STRIDES if v in values)


def _refine(dim: int = 32, mid_dim: int = 64) -> nn.Sequential:
    """Same-resolution refinement of SAM's upscaled features: Conv3 -> LN2d -> GELU -> Conv3."""
    return nn.Sequential(
        nn.Conv2d(dim, mid_dim, 3, padding=1),
        LayerNorm2d(mid_dim),
        nn.GELU(),
        nn.Conv2d(mid_dim, dim, 3, padding=1),
    )


def project_refined(refine: nn.Sequential, features: torch.Tensor, vectors: torch.Tensor) -> torch.Tensor:
    """``vectors . refine(features)``: ``[K, T, C]`` token vectors, ``[K, C, H, W]`` maps -> ``[K, T, H, W]``.

    The same function as ``vectors @ refine(features).flatten(2)``, with the last (linear) conv folded
    into the token vectors: ``v . conv(x) = sum_taps shift((W_tap^T v) . x) + v . b``. The per-prompt
    cost of that conv drops from ``C_mid * C * 9`` to ``C_mid * T * 9`` multiply-adds per pixel (32x for
    the mask token, 8x for the 4 grasp tokens), which is most of the per-prompt decode time at S/4.
    """
    conv1, norm, act, conv2 = refine
    if conv2.stride != (1, 1) or conv2.dilation != (1, 1) or conv2.groups != 1:
        raise ValueError("project_refined needs a stride-1, undilated, ungrouped last conv")
    x = act(norm(conv1(features)))  # [K, Cm, H, W]
    k, _, h, w = x.shape
    t = vectors.shape[1]
    kh, kw = conv2.kernel_size
    # conv(x)[p] = sum_tap W_tap x[p + off(tap)], so v . conv(x)[p] = sum_tap z_tap[p + off(tap)] with
    # z_tap = (W_tap^T v) . x. col2im (F.fold) sums cols_tap[p - off(tap)]: feeding it the kernel
    # rotated by 180 degrees turns that into the shifts the convolution needs, in one pass.
    weight = conv2.weight.flip(-1, -2).to(vectors.dtype)  # [C, Cm, kh, kw]
    folded = torch.einsum("ktc,cmij->ktijm", vectors, weight).reshape(k, t * kh * kw, -1)
    # Pixels-major product: with LayerNorm2d's channels-last output the operand is a view, and in the
    # backward pass the gradient of ``x`` comes back channels-last like ``x`` itself (a mismatch sends
    # GELU's backward to a strided kernel that costs ~3x more).
    pixels = x.permute(0, 2, 3, 1).reshape(k, h * w, -1)  # [K, H*W, Cm]
    cols = (pixels @ folded.to(x.dtype).transpose(1, 2)).transpose(1, 2)  # [K, T*kh*kw, H*W]
    out = F.fold(cols.reshape(k * t, kh * kw, h * w), (h, w), (kh, kw), padding=conv2.padding)
    out = out.view(k, t, h, w)
    if conv2.bias is not None:
        out = out + (vectors @ conv2.bias.to(vectors.dtype)).to(out.dtype)[..., None, None]
    return out


class GraspHeader(nn.Module):
    """Per-channel scalar gains on the four grasp maps (the official ``ConvGraspHeader``, 0 layers).

    quality and width are non-negative (ReLU); cos 2t and sin 2t are linear. Works on batched
    ``[K, 4, H, W]`` input (the official header only works one sample at a time).
    """

    def __init__(self) -> None:
        super().__init__()
        self.quality = nn.Conv2d(1, 1, 1, bias=False)
        self.width = nn.Conv2d(1, 1, 1, bias=False)
        self.angle_cos = nn.Conv2d(1, 1, 1, bias=False)
        self.angle_sin = nn.Conv2d(1, 1, 1, bias=False)
        for conv in (self.quality, self.width, self.angle_cos, self.angle_sin):
            # Start at gain 1: the official kaiming init can start a gain negative, and a negative
            # gain under the ReLU leaves quality/width at zero with no gradient.
            nn.init.ones_(conv.weight)

    def forward(self, grasp: torch.Tensor) -> dict[str, torch.Tensor]:
        if grasp.ndim != 4 or grasp.shape[1] != NUM_GRASP_TOKENS:
            raise ValueError(f"GraspHeader expects [K, 4, H, W], got {tuple(grasp.shape)}")
        return {
            "quality": F.relu(self.quality(grasp[:, 0:1])),
            "width": F.relu(self.width(grasp[:, 1:2])),
            "angle_cos": self.angle_cos(grasp[:, 2:3]),
            "angle_sin": self.angle_sin(grasp[:, 3:4]),
        }


class GraspDecoder(nn.Module):
    """New decoder parts: HQ mask token, 4 grasp tokens, their MLPs, G.S. fusion, grasp header.

    Args:
        early_dims: channels of each early encoder feature, in ``early_strides`` order.
        fusion_dim: middle width of ``compress_vit_feat*`` (128 for TinyViT and ViT-t, 256 for ViT-s:
            the dimensions behind the paper's trainable-parameter figures).
        transformer_dim: SAM's token width (256).
        early_strides: input pixels per cell of each early feature: ``(16,)`` (the paper), ``(4,)``
            or ``(16, 4)`` (see the module docstring).
        angle_bins: 0 (the paper: the angle regressed as cos 2t, sin 2t) or the number of angle bins
            classified per pixel (see the module docstring).
        mask_shape: let the grasp branch see the predicted mask (see the module docstring).
        angle_quality: the angle bins carry their own grasp quality and opening (needs
            ``angle_bins``; see the module docstring).
    """

    def __init__(
        self,
        early_dims: Sequence[int],
        fusion_dim: int = 128,
        transformer_dim: int = 256,
        early_strides: Sequence[int] = (16,),
        angle_bins: int = 0,
        mask_shape: bool = False,
        angle_quality: bool = False,
    ) -> None:
        super().__init__()
        strides = check_early_strides(early_strides)
        self.angle_bins = check_angle_bins(angle_bins)
        self.angle_quality = check_angle_quality(angle_quality, self.angle_bins)
        if tuple(early_strides) != strides or len(early_dims) != len(strides):
            raise ValueError(f"early_dims {tuple(early_dims)} must match early_strides {strides} "
                             "(S/16 first)")
        d = transformer_dim
        self.hf_token = nn.Embedding(1, d)
        self.hf_mlp = SamMLP(d, d, 32, 3)
        self.grasp_token = nn.Embedding(NUM_GRASP_TOKENS, d)
        self.grasp_mlp = nn.ModuleList(SamMLP(d, d, 32, 3) for _ in range(NUM_GRASP_TOKENS))
        if self.angle_bins:
            self.angle_token = nn.Embedding(1, d)
            self.angle_mlp = SamMLP(d, d, 32 * self.angle_bins, 3)
        if self.angle_quality:
            self.bin_width_mlp = SamMLP(d, d, 32 * self.angle_bins, 3)
        self.mask_shape = bool(mask_shape)
        if self.mask_shape:
            self.mask_shape_net = nn.Sequential(
                nn.Conv2d(1, 16, 5, padding=2),
                nn.GELU(),
                nn.Conv2d(16, 16, 5, padding=4, dilation=2),
                nn.GELU(),
                nn.Conv2d(16, 32, 5, padding=8, dilation=4),
            )
        dims = dict(zip(strides, early_dims))
        if 16 in dims:
            self.compress_vit_feat = _upscale4(dims[16], fusion_dim)
            self.compress_vit_feat_g = _upscale4(dims[16], fusion_dim)
        if 4 in dims:
            self.compress_stage0_feat = _project(dims[4], fusion_dim)
            self.compress_stage0_feat_g = _project(dims[4], fusion_dim)
        self.embedding_encoder_mask = _upscale4(d, d // 4)
        self.embedding_encoder_grasp = _upscale4(d, d // 4)
        self.embedding_maskfeature = _refine()
        self.embedding_graspfeature = _refine()
        self.grasp_header = GraspHeader()
        self.early_dims, self.fusion_dim, self.transformer_dim = tuple(early_dims), fusion_dim, d
        self.early_strides = strides
        # Heads whose maps the bins replace stay in the state dict (one layout for every decoder) but do
        # not train: a parameter that never gets a gradient stalls DDP's all-reduce.
        replaced = (2, 3) if self.angle_bins else ()
        if self.angle_quality:
            replaced = (0, 1, 2, 3)
        for i in replaced:
            self.grasp_mlp[i].requires_grad_(False)
            getattr(self.grasp_header, GRASP_CHANNELS[i]).requires_grad_(False)

    def image_features(
        self, embedding: torch.Tensor, early: Sequence[torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Prompt-independent fusion of the image embedding ``[B,256,h,h]`` and the early features
        (one per ``early_strides`` entry: ``[B,Cv,h,h]`` at 16, ``[B,Cv4,4h,4h]`` at 4):
        ``(F_mask, F_grasp)``, each ``[B, 32, 4h, 4h]``."""
        if len(early) != len(self.early_strides):
            raise ValueError(f"{len(early)} early features given, decoder expects one per stride "
                             f"{self.early_strides}")
        mask = self.embedding_encoder_mask(embedding)
        grasp = self.embedding_encoder_grasp(embedding)
        for stride, dim, feat in zip(self.early_strides, self.early_dims, early):
            side = embedding.shape[-1] * 16 // stride
            if feat.ndim != 4 or feat.shape[1] != dim or tuple(feat.shape[-2:]) != (side, side):
                raise ValueError(f"the stride-{stride} early feature must be [B, {dim}, {side}, {side}] "
                                 f"for a {embedding.shape[-1]}² embedding, got {tuple(feat.shape)}")
            if stride == 16:
                mask = mask + self.compress_vit_feat(feat)
                grasp = grasp + self.compress_vit_feat_g(feat)
            else:
                mask = mask + self.compress_stage0_feat(feat)
                grasp = grasp + self.compress_stage0_feat_g(feat)
        return mask, grasp

    def forward(
        self,
        sam_decoder: nn.Module,
        src: torch.Tensor,
        image_pe: torch.Tensor,
        sparse: torch.Tensor,
        mask_features: torch.Tensor,
        grasp_features: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """Run the frozen two-way transformer with the extra tokens and predict mask + grasp maps.

        Args:
            sam_decoder: SAM's mask decoder (frozen; provides transformer, tokens, upscaling).
            src: image embedding per (image, prompt) pair, dense prompt already added, ``[K,256,h,h]``.
            image_pe: ``[1 or K, 256, h, h]`` dense positional encoding.
            sparse: prompt tokens ``[K, T, 256]``.
            mask_features, grasp_features: ``image_features`` output, ``[B, 32, H, H]`` with
                ``K = B * P`` ordered image-major (all prompts of image 0 first).

        Returns:
            ``mask`` logits and ``quality``/``width``/``angle_cos``/``angle_sin``, each ``[K, 1, H, H]``;
            with ``angle_bins`` also ``angle_logits`` ``[K, A, H, H]``, and with ``angle_quality``
            ``width_bins`` ``[K, A, H, H]`` (``quality``, ``width`` and the angle then come from the bins).
        """
        k = src.shape[0]
        b = mask_features.shape[0]
        if k % b:
            raise ValueError(f"{k} (image, prompt) pairs do not split evenly over {b} images")
        sam_tokens = torch.cat([sam_decoder.iou_token.weight, sam_decoder.mask_tokens.weight], dim=0)
        learned = [self.hf_token.weight, self.grasp_token.weight]
        if self.angle_bins:
            learned.append(self.angle_token.weight)
        learned = torch.cat(learned, dim=0)
        tokens = torch.cat([sam_tokens, learned.to(sam_tokens.dtype)], dim=0)
        tokens = torch.cat([tokens.unsqueeze(0).expand(k, -1, -1), sparse.to(tokens.dtype)], dim=1)
        pos = image_pe if image_pe.shape[0] == k else image_pe.expand(k, -1, -1, -1)

        hs, src_out = sam_decoder.transformer(src, pos, tokens)
        c, h, w = src.shape[1:]
        upscaled = sam_decoder.output_upscaling(src_out.transpose(1, 2).reshape(k, c, h, w))
        hq_index = sam_tokens.shape[0]

        out_hw = upscaled.shape[-2:]
        h_mask = self.hf_mlp(hs[:, hq_index]).unsqueeze(1)  # [K, 1, 32]
        h_grasp = torch.stack(
            [mlp(hs[:, hq_index + 1 + i]) for i, mlp in enumerate(self.grasp_mlp)], dim=1
        )  # [K, 4, 32]
        if self.angle_bins:
            # The angle vectors ride along with the grasp ones: the same fused grasp features.
            h_token = hs[:, hq_index + 1 + NUM_GRASP_TOKENS]
            h_extra = [self.angle_mlp(h_token).view(k, self.angle_bins, -1)]
            if self.angle_quality:
                h_extra.append(self.bin_width_mlp(h_token).view(k, self.angle_bins, -1))
            h_grasp = torch.cat([h_grasp, *h_extra], dim=1)  # [K, 4 + A (+ A), 32]
        if fast_paths_enabled():
            # h . (refine(U) + F) = h . refine(U) + h . F; the image term is one matmul per image
            # over all of its prompts' vectors.
            def image_term(vectors: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
                t = vectors.shape[1]
                v = vectors.reshape(b, (k // b) * t, -1).to(feats.dtype)
                return (v @ feats.flatten(2)).view(k, t, *out_hw)

            mask = project_refined(self.embedding_maskfeature, upscaled, h_mask)
            mask = mask + image_term(h_mask, mask_features)
            grasp = project_refined(self.embedding_graspfeature, upscaled, h_grasp)
            grasp = grasp + image_term(h_grasp, grasp_features)
        else:
            # Broadcast the once-per-image features over that image's prompts instead of copying them.
            mask_feat = (self.embedding_maskfeature(upscaled).unflatten(0, (b, k // b))
                         + mask_features[:, None])
            grasp_feat = (self.embedding_graspfeature(upscaled).unflatten(0, (b, k // b))
                          + grasp_features[:, None])
            mask_feat, grasp_feat = mask_feat.flatten(0, 1).flatten(2), grasp_feat.flatten(0, 1).flatten(2)
            mask = (h_mask @ mask_feat).view(k, 1, *out_hw)
            grasp = (h_grasp @ grasp_feat).view(k, h_grasp.shape[1], *out_hw)
        if self.mask_shape:
            shape = self.mask_shape_net(mask.detach().sigmoid().to(h_grasp.dtype))  # [K, 32, H, W]
            grasp = grasp + (h_grasp @ shape.flatten(2)).view_as(grasp)
        out = self.grasp_header(grasp[:, :NUM_GRASP_TOKENS])
        if self.angle_bins:
            logits = grasp[:, NUM_GRASP_TOKENS : NUM_GRASP_TOKENS + self.angle_bins]
            cos, sin = angle_from_bins(logits, multilabel=self.angle_quality)
            out["angle_cos"], out["angle_sin"], out["angle_logits"] = cos[:, None], sin[:, None], logits
        if self.angle_quality:
            widths = F.relu(grasp[:, NUM_GRASP_TOKENS + self.angle_bins :])
            quality, top = logits.sigmoid().max(dim=1, keepdim=True)
            out["quality"], out["width"], out["width_bins"] = quality, widths.gather(1, top), widths
        out["mask"] = mask
        return out
