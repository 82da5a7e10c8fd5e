"""SAM's two-way transformer (tokens <-> image cross-attention), in both official flavours.

``style="sam"`` (SAM / MobileSAM) and ``style="efficient_sam"`` differ in three places, all of which
change the numbers, so each flavour reproduces its own pretrained weights:

* the MLP: SAM's ``lin1``/``lin2`` (ReLU for MobileSAM) vs EfficientSAM's ``layers.0.0``/``fc`` (GELU);
* the token self-attention of the first block (``skip_first_layer_pe``): SAM *replaces* the queries
  by the attention output, EfficientSAM adds it as a residual;
* in the other blocks SAM adds the query PE to q and k only (``v`` = queries, residual on the plain
  queries), while EfficientSAM adds the PE to the queries themselves before attending (so q = k = v
  and the residual carry the PE).

Attention layers with ``downsample_rate`` 2 project to 128 channels (keys ``*_proj`` 128x256).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from graspsam.modeling.common import FeedForward, LinearActMLP
from graspsam.modeling.fast_paths import fast_paths_enabled

__all__ = ["Attention", "TwoWayAttentionBlock", "TwoWayTransformer"]

_STYLES = ("sam", "efficient_sam")
# At most this many keys, CPU attention runs as plain matmul / softmax / matmul (see Attention.forward).
_FEW_KEYS = 64


class Attention(nn.Module):
    """Multi-head attention whose q/k/v projections may shrink the width by ``downsample_rate``."""

    def __init__(self, embedding_dim: int, num_heads: int, downsample_rate: int = 1) -> None:
        super().__init__()
        self.internal_dim = embedding_dim // downsample_rate
        if self.internal_dim % num_heads:
            raise ValueError(f"num_heads {num_heads} must divide the internal width {self.internal_dim}")
        self.num_heads = num_heads
        self.q_proj = nn.Linear(embedding_dim, self.internal_dim)
        self.k_proj = nn.Linear(embedding_dim, self.internal_dim)
        self.v_proj = nn.Linear(embedding_dim, self.internal_dim)
        self.out_proj = nn.Linear(self.internal_dim, embedding_dim)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        return x.reshape(b, n, self.num_heads, c // self.num_heads).transpose(1, 2)

    def forward(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        q = self._heads(self.q_proj(q))
        k = self._heads(self.k_proj(k))
        v = self._heads(self.v_proj(v))
        if fast_paths_enabled() and not (q.device.type == "cpu" and k.shape[-2] <= _FEW_KEYS):
            # softmax(q k^T / sqrt(d)) v: SDPA's default scale is the same 1/sqrt(head_dim).
            out = F.scaled_dot_product_attention(q, k, v)
        else:
            # Also the fast path on CPU when the keys are few (image -> token attention: 4096 queries,
            # ~20 prompt tokens): there SDPA's CPU kernel takes ~5x as long as these three ops.
            attn = q @ k.permute(0, 1, 3, 2)
            attn = attn / math.sqrt(q.shape[-1])
            out = torch.softmax(attn, dim=-1) @ v
        b, h, n, c = out.shape
        return self.out_proj(out.transpose(1, 2).reshape(b, n, h * c))


class TwoWayAttentionBlock(nn.Module):
    """Self-attn on tokens, tokens->image cross-attn, token MLP, image->tokens cross-attn."""

    def __init__(
        self,
        embedding_dim: int,
        num_heads: int,
        mlp_dim: int,
        activation: type[nn.Module],
        attention_downsample_rate: int = 2,
        skip_first_layer_pe: bool = False,
        style: str = "sam",
    ) -> None:
        super().__init__()
        if style not in _STYLES:
            raise ValueError(f"style must be one of {_STYLES}, got {style!r}")
        self.style = style
        self.self_attn = Attention(embedding_dim, num_heads)
        self.norm1 = nn.LayerNorm(embedding_dim)
        self.cross_attn_token_to_image = Attention(embedding_dim, num_heads, attention_downsample_rate)
        self.norm2 = nn.LayerNorm(embedding_dim)
        self.mlp: nn.Module
        if style == "sam":
            self.mlp = FeedForward(embedding_dim, mlp_dim, activation)
        else:
            self.mlp = LinearActMLP(embedding_dim, mlp_dim, embedding_dim, 1, activation)
        self.norm3 = nn.LayerNorm(embedding_dim)
        self.norm4 = nn.LayerNorm(embedding_dim)
        self.cross_attn_image_to_token = Attention(embedding_dim, num_heads, attention_downsample_rate)
        self.skip_first_layer_pe = skip_first_layer_pe

    def forward(
        self, queries: torch.Tensor, keys: torch.Tensor, query_pe: torch.Tensor, key_pe: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if self.style == "sam":
            if self.skip_first_layer_pe:
                queries = self.self_attn(q=queries, k=queries, v=queries)
            else:
                q = queries + query_pe
                queries = queries + self.self_attn(q=q, k=q, v=queries)
        else:
            if not self.skip_first_layer_pe:
                queries = queries + query_pe
            queries = queries + self.self_attn(q=queries, k=queries, v=queries)
        queries = self.norm1(queries)

        q = queries + query_pe
        # ``keys`` is not updated before the image -> token attention: one sum serves both.
        k = keys + key_pe
        queries = self.norm2(queries + self.cross_attn_token_to_image(q=q, k=k, v=keys))

        queries = self.norm3(queries + self.mlp(queries))

        q = queries + query_pe
        keys = self.norm4(keys + self.cross_attn_image_to_token(q=k, k=q, v=queries))
        return queries, keys


class TwoWayTransformer(nn.Module):
    """``depth`` two-way blocks, then a final token->image attention and LayerNorm.

    ``forward(image_embedding [B, C, h, w], image_pe [B, C, h, w], point_embedding [B, T, C])``
    returns ``(tokens [B, T, C], image [B, h*w, C])``.
    """

    def __init__(
        self,
        depth: int = 2,
        embedding_dim: int = 256,
        num_heads: int = 8,
        mlp_dim: int = 2048,
        activation: type[nn.Module] = nn.ReLU,
        attention_downsample_rate: int = 2,
        style: str = "sam",
    ) -> None:
        super().__init__()
        self.style = style
        self.embedding_dim = embedding_dim
        self.layers = nn.ModuleList(
            TwoWayAttentionBlock(
                embedding_dim,
                num_heads,
                mlp_dim,
                activation,
                attention_downsample_rate,
                skip_first_layer_pe=(i == 0),
                style=style,
            )
            for i in range(depth)
        )
        self.final_attn_token_to_image = Attention(embedding_dim, num_heads, attention_downsample_rate)
        self.norm_final_attn = nn.LayerNorm(embedding_dim)

    def forward(
        self, image_embedding: torch.Tensor, image_pe: torch.Tensor, point_embedding: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        image_embedding = image_embedding.flatten(2).permute(0, 2, 1)
        image_pe = image_pe.flatten(2).permute(0, 2, 1)
        queries, keys = point_embedding, image_embedding
        for layer in self.layers:
            queries, keys = layer(queries, keys, query_pe=point_embedding, key_pe=image_pe)
        q = queries + point_embedding
        k = keys + image_pe
        queries = self.norm_final_attn(queries + self.final_attn_token_to_image(q=q, k=k, v=keys))
        return queries, keys
