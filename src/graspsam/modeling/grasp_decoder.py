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
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from .common import ConvTranspose2x2, LayerNorm2d, SamMLP
from .fast_paths import fast_paths_enabled

NUM_GRASP_TOKENS = 4


def _upscale4(in_dim: int, mid_dim: int, out_dim: int = 32) -> nn.Sequential:
    """x4 upsampling: ConvT(2, 2) -> LN2d -> GELU -> ConvT(2, 2)."""
    return nn.Sequential(
        ConvTranspose2x2(in_dim, mid_dim),
        LayerNorm2d(mid_dim),
        nn.GELU(),
        ConvTranspose2x2(mid_dim, out_dim),
    )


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
    folded = folded.to(x.dtype)
    if torch.is_grad_enabled() and (x.requires_grad or folded.requires_grad):
        cols = (pixels @ folded.transpose(1, 2)).transpose(1, 2)  # [K, T*kh*kw, H*W]
    else:
        # Without a backward pass, the product in fold's layout: no transposed copy of ``cols``
        # (4 x 9 x 256² floats per prompt at 1024 px).
        cols = folded @ pixels.transpose(1, 2)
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
        if fast_paths_enabled():
            # A 1x1 conv of one channel is one product per pixel: the same numbers as the conv,
            # without four oneDNN calls (and their layout reorders) on [K, 1, H, W] slices.
            gains = [m.weight.reshape(()).to(grasp.dtype)
                     for m in (self.quality, self.width, self.angle_cos, self.angle_sin)]
            return {
                "quality": F.relu(grasp[:, 0:1] * gains[0]),
                "width": F.relu(grasp[:, 1:2] * gains[1]),
                "angle_cos": grasp[:, 2:3] * gains[2],
                "angle_sin": grasp[:, 3:4] * gains[3],
            }
        return {
            "quality": F.relu(self.quality(grasp[:, 0:1])),
            "width": F.relu(self.width(grasp[:, 1:2])),
            "angle_cos": self.angle_cos(grasp[:, 2:3]),
            "angle_sin": self.angle_sin(grasp[:, 3:4]),
        }


class GraspDecoder(nn.Module):
    """New decoder parts: HQ mask token, 4 grasp tokens, their MLPs, G.S. fusion, grasp header.

    Args:
        early_dim: channels ``Cv`` of the early encoder feature ``V``.
        fusion_dim: middle width of ``compress_vit_feat*`` (128 for TinyViT and ViT-t, 256 for ViT-s:
            the dimensions behind the paper's trainable-parameter figures).
        transformer_dim: SAM's token width (256).
    """

    def __init__(self, early_dim: int, fusion_dim: int = 128, transformer_dim: int = 256) -> None:
        super().__init__()
        d = transformer_dim
        self.hf_token = nn.Embedding(1, d)
        self.hf_mlp = SamMLP(d, d, 32, 3)
        self.grasp_token = nn.Embedding(NUM_GRASP_TOKENS, d)
        self.grasp_mlp = nn.ModuleList(SamMLP(d, d, 32, 3) for _ in range(NUM_GRASP_TOKENS))
        self.compress_vit_feat = _upscale4(early_dim, fusion_dim)
        self.compress_vit_feat_g = _upscale4(early_dim, fusion_dim)
        self.embedding_encoder_mask = _upscale4(d, d // 4)
        self.embedding_encoder_grasp = _upscale4(d, d // 4)
        self.embedding_maskfeature = _refine()
        self.embedding_graspfeature = _refine()
        self.grasp_header = GraspHeader()
        self.early_dim, self.fusion_dim, self.transformer_dim = early_dim, fusion_dim, d

    def image_features(
        self, embedding: torch.Tensor, early: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Prompt-independent fusion of the image embedding ``E [B,256,h,h]`` and the early feature
        ``V [B,Cv,h,h]``: ``(F_mask, F_grasp)``, each ``[B, 32, 4h, 4h]``."""
        side = embedding.shape[-1]
        if early.ndim != 4 or early.shape[1] != self.early_dim or tuple(early.shape[-2:]) != (side, side):
            raise ValueError(f"the early feature must be [B, {self.early_dim}, {side}, {side}] for a "
                             f"{side}² embedding, got {tuple(early.shape)}")
        mask = self.embedding_encoder_mask(embedding) + self.compress_vit_feat(early)
        grasp = self.embedding_encoder_grasp(embedding) + self.compress_vit_feat_g(early)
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
            ``mask`` logits and ``quality``/``width``/``angle_cos``/``angle_sin``, each ``[K, 1, H, H]``.
        """
        k = src.shape[0]
        b = mask_features.shape[0]
        if k % b:
            raise ValueError(f"{k} (image, prompt) pairs do not split evenly over {b} images")
        sam_tokens = torch.cat([sam_decoder.iou_token.weight, sam_decoder.mask_tokens.weight], dim=0)
        learned = torch.cat([self.hf_token.weight, self.grasp_token.weight], dim=0)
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
            grasp = (h_grasp @ grasp_feat).view(k, NUM_GRASP_TOKENS, *out_hw)
        out = self.grasp_header(grasp)
        out["mask"] = mask
        return out
