"""Mask decoders of SAM/MobileSAM and of EfficientSAM.

Both predict ``num_mask_tokens = num_multimask_outputs + 1`` masks (token 0 is the single-mask
output, tokens 1..3 the multimask outputs) and one IoU score per mask from an IoU token, with the
same two-way transformer layout. They differ in:

============================  ============================  ==================================
                              SAM / MobileSAM               EfficientSAM
============================  ============================  ==================================
dense prompt                  added to the image embedding  none
upscaling (x4)                ConvT, LayerNorm2d, GELU,      ConvT, GroupNorm(1, 64), GELU,
                              ConvT, GELU                   ConvT, GELU
hypernetwork MLPs             3 Linear, ReLU                2 x (Linear + GELU), Linear
IoU head                      3 Linear, ReLU                2 x (Linear + GELU), Linear
transformer                   ``style="sam"``, ReLU MLP     ``style="efficient_sam"``, GELU MLP
============================  ============================  ==================================

Common interface (what GraspSAM's decoder builds on): ``transformer``, ``iou_token``,
``mask_tokens``, ``output_upscaling`` (a module ``[B, 256, h, w] -> [B, 32, 4h, 4w]``),
``output_hypernetworks_mlps``, ``iou_prediction_head``, ``num_mask_tokens`` and
``forward(image_embeddings, image_pe, sparse, dense, multimask_output)``.
"""

from __future__ import annotations

import torch
from torch import nn

from graspsam.modeling.common import ConvTranspose2x2, LayerNorm2d, LinearActMLP, SamMLP, UpscalingSequential
from graspsam.modeling.transformer import TwoWayTransformer

__all__ = ["EfficientSamMaskDecoder", "SamMaskDecoder", "UpscalingStack"]


class UpscalingStack(nn.Module):
    """Runs a list of upscaling stages in order; a view used as EfficientSAM's ``output_upscaling``."""

    def __init__(self, stages: nn.ModuleList) -> None:
        super().__init__()
        self.stages = stages

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for stage in self.stages:
            x = stage(x)
        return x


class _MaskDecoderBase(nn.Module):
    transformer: TwoWayTransformer
    iou_token: nn.Embedding
    mask_tokens: nn.Embedding
    output_hypernetworks_mlps: nn.ModuleList
    iou_prediction_head: nn.Module
    num_mask_tokens: int
    output_upscaling: nn.Module

    def _init_tokens(
        self,
        transformer_dim: int,
        transformer: TwoWayTransformer | None,
        num_multimask_outputs: int,
        activation: type[nn.Module],
        style: str,
    ) -> None:
        # Registration order is the official state-dict key order: transformer, iou_token, mask_tokens.
        self.transformer_dim = transformer_dim
        self.transformer = (
            transformer
            if transformer is not None
            else TwoWayTransformer(embedding_dim=transformer_dim, activation=activation, style=style)
        )
        self.num_multimask_outputs = num_multimask_outputs
        self.iou_token = nn.Embedding(1, transformer_dim)
        self.num_mask_tokens = num_multimask_outputs + 1
        self.mask_tokens = nn.Embedding(self.num_mask_tokens, transformer_dim)

    def _prepare(
        self,
        image_embeddings: torch.Tensor,
        image_pe: torch.Tensor,
        sparse_prompt_embeddings: torch.Tensor,
        dense_prompt_embeddings: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b = sparse_prompt_embeddings.shape[0]
        if image_embeddings.shape[0] == b:
            src = image_embeddings
        elif image_embeddings.shape[0] == 1:
            # One image, several prompts (SAM's repeat_interleave case).
            src = image_embeddings.expand(b, -1, -1, -1)
        else:
            raise ValueError(
                f"image embeddings batch {image_embeddings.shape[0]} does not match the "
                f"prompt batch {b} (use one image, or one image per prompt)"
            )
        if dense_prompt_embeddings is not None:
            src = src + dense_prompt_embeddings
        pos_src = image_pe.expand(b, -1, -1, -1)
        output_tokens = torch.cat([self.iou_token.weight, self.mask_tokens.weight], dim=0)
        tokens = torch.cat([output_tokens.unsqueeze(0).expand(b, -1, -1), sparse_prompt_embeddings], dim=1)
        return src, pos_src, tokens

    def predict_masks(
        self,
        image_embeddings: torch.Tensor,
        image_pe: torch.Tensor,
        sparse_prompt_embeddings: torch.Tensor,
        dense_prompt_embeddings: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """All ``num_mask_tokens`` masks ``[B, M, 4h, 4w]`` (logits) and IoU scores ``[B, M]``."""
        src, pos_src, tokens = self._prepare(
            image_embeddings, image_pe, sparse_prompt_embeddings, dense_prompt_embeddings
        )
        b, c, h, w = src.shape
        hs, src = self.transformer(src, pos_src, tokens)
        iou_token_out = hs[:, 0, :]
        mask_tokens_out = hs[:, 1 : 1 + self.num_mask_tokens, :]
        upscaled = self.output_upscaling(src.transpose(1, 2).reshape(b, c, h, w))
        hyper_in = torch.stack(
            [mlp(mask_tokens_out[:, i, :]) for i, mlp in enumerate(self.output_hypernetworks_mlps)], dim=1
        )
        b, c, h, w = upscaled.shape
        masks = (hyper_in @ upscaled.view(b, c, h * w)).view(b, -1, h, w)
        return masks, self.iou_prediction_head(iou_token_out)

    def forward(
        self,
        image_embeddings: torch.Tensor,
        image_pe: torch.Tensor,
        sparse_prompt_embeddings: torch.Tensor,
        dense_prompt_embeddings: torch.Tensor | None = None,
        multimask_output: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Masks and IoU scores: the 3 multimask outputs, or the single-mask output (token 0)."""
        masks, iou = self.predict_masks(
            image_embeddings, image_pe, sparse_prompt_embeddings, dense_prompt_embeddings
        )
        sl = slice(1, None) if multimask_output and self.num_mask_tokens > 1 else slice(0, 1)
        return masks[:, sl], iou[:, sl]


class SamMaskDecoder(_MaskDecoderBase):
    """SAM's mask decoder (MobileSAM uses it unchanged)."""

    family = "mobile_sam"

    def __init__(
        self,
        transformer_dim: int = 256,
        transformer: TwoWayTransformer | None = None,
        num_multimask_outputs: int = 3,
        iou_head_depth: int = 3,
        iou_head_hidden_dim: int = 256,
    ) -> None:
        super().__init__()
        self._init_tokens(transformer_dim, transformer, num_multimask_outputs, nn.ReLU, "sam")
        self.output_upscaling = UpscalingSequential(
            ConvTranspose2x2(transformer_dim, transformer_dim // 4),
            LayerNorm2d(transformer_dim // 4),
            nn.GELU(),
            ConvTranspose2x2(transformer_dim // 4, transformer_dim // 8),
            nn.GELU(),
        )
        self.output_hypernetworks_mlps = nn.ModuleList(
            SamMLP(transformer_dim, transformer_dim, transformer_dim // 8, 3)
            for _ in range(self.num_mask_tokens)
        )
        self.iou_prediction_head = SamMLP(
            transformer_dim, iou_head_hidden_dim, self.num_mask_tokens, iou_head_depth
        )


class EfficientSamMaskDecoder(_MaskDecoderBase):
    """EfficientSAM's mask decoder. There is no dense prompt: pass ``dense_prompt_embeddings=None``.

    The upscaler is stored as ``final_output_upscaling_layers`` (the official key prefix);
    ``output_upscaling`` is a view over the same modules, not a second copy, so the state dict keeps
    exactly the official keys.
    """

    family = "efficient_sam"

    def __init__(
        self,
        transformer_dim: int = 256,
        transformer: TwoWayTransformer | None = None,
        num_multimask_outputs: int = 3,
        iou_head_depth: int = 2,
        iou_head_hidden_dim: int = 256,
        upscaling_layer_dims: tuple[int, ...] = (64, 32),
    ) -> None:
        super().__init__()
        self._init_tokens(transformer_dim, transformer, num_multimask_outputs, nn.GELU, "efficient_sam")
        stages = []
        dim = transformer_dim
        for i, out in enumerate(upscaling_layer_dims):
            last = i == len(upscaling_layer_dims) - 1
            stages.append(
                UpscalingSequential(
                    ConvTranspose2x2(dim, out),
                    nn.Identity() if last else nn.GroupNorm(1, out),
                    nn.GELU(),
                )
            )
            dim = out
        self.final_output_upscaling_layers = nn.ModuleList(stages)
        self.output_hypernetworks_mlps = nn.ModuleList(
            LinearActMLP(transformer_dim, transformer_dim, dim, 2, nn.GELU)
            for _ in range(self.num_mask_tokens)
        )
        # iou_head_depth counts the activated hidden layers; the official builder passes 3 - 1 = 2.
        self.iou_prediction_head = LinearActMLP(
            transformer_dim, iou_head_hidden_dim, self.num_mask_tokens, iou_head_depth, nn.GELU
        )

    @property
    def output_upscaling(self) -> nn.Module:  # type: ignore[override]
        return UpscalingStack(self.final_output_upscaling_layers)

    def predict_masks(
        self,
        image_embeddings: torch.Tensor,
        image_pe: torch.Tensor,
        sparse_prompt_embeddings: torch.Tensor,
        dense_prompt_embeddings: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if dense_prompt_embeddings is not None:
            raise ValueError("EfficientSAM's mask decoder takes no dense prompt embedding")
        return super().predict_masks(image_embeddings, image_pe, sparse_prompt_embeddings, None)
