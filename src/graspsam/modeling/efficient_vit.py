"""EfficientSAM's plain ViT image encoder (ViT-Ti: 192-d / 3 heads, ViT-S: 384-d / 6 heads).

Re-implemented from ``notes/weights_backbones.md`` §2.2: 16x16 patch embedding, an absolute position
embedding pretrained on a 14x14 grid (224 px, plus a cls slot the encoder never uses) that is resized
**bicubic** (align_corners=False) to the S/16 grid at every forward, 12 pre-norm blocks with global
attention (LayerNorm eps 1e-6, qkv bias, GELU MLP x4), no final norm, then SAM's conv neck.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from graspsam.modeling.common import LayerNorm2d
from graspsam.modeling.fast_paths import fast_paths_enabled
from graspsam.modeling.fused_ops import fusable, linear_gelu

__all__ = ["EfficientViT", "resize_abs_pos"]


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, in_chans: int, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x)


class Attention(nn.Module):
    """Global multi-head self-attention; ``qkv`` is laid out [Q | K | V] (each head-major)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        if fast_paths_enabled():
            # Same softmax(q k^T * scale) v (SDPA's default scale is head_dim^-0.5), computed blockwise
            # by the fused kernel: the 4096 x 4096 attention matrix per head at 1024 px is never
            # materialised, nor kept for the backward pass.
            out = F.scaled_dot_product_attention(q, k, v)
        else:
            attn = ((q @ k.transpose(-2, -1)) * self.scale).softmax(dim=-1)
            out = attn @ v
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # type() check: an int8-quantised fc1 (modeling.quantization) has no float weight to fuse.
        if type(self.fc1) is nn.Linear and fusable(x, self.act, self.fc1.weight, self.fc1.bias):
            return self.fc2(linear_gelu(x, self.fc1.weight, self.fc1.bias))
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


def resize_abs_pos(pos_embed: torch.Tensor, size: int, has_cls_token: bool = True) -> torch.Tensor:
    """``[1, 1 + g*g, C]`` position table -> ``[1, size, size, C]`` (cls dropped, bicubic resize)."""
    if has_cls_token:
        pos_embed = pos_embed[:, 1:]
    g = math.isqrt(pos_embed.shape[1])
    if g * g != pos_embed.shape[1]:
        raise ValueError(f"position embedding has {pos_embed.shape[1]} grid entries, not a square")
    grid = pos_embed.reshape(1, g, g, -1)
    if g == size:
        return grid
    grid = F.interpolate(grid.permute(0, 3, 1, 2), size=(size, size), mode="bicubic", align_corners=False)
    return grid.permute(0, 2, 3, 1)


class EfficientViT(nn.Module):
    """EfficientSAM image encoder returning ``(embedding [B, out_chans, S/16, S/16], interm)``.

    ``interm`` has one ``[B, S/16, S/16, C]`` tensor per block (block outputs, channels-last);
    GraspSAM uses ``interm[0]``, the output of block 0.

    Args:
        pretrain_img_size: the grid of ``pos_embed`` is ``pretrain_img_size / patch_size`` (14 for
            the official 224-px pretraining), resized to ``img_size / patch_size`` on the fly.
    """

    def __init__(
        self,
        img_size: int = 1024,
        patch_size: int = 16,
        in_chans: int = 3,
        embed_dim: int = 192,
        depth: int = 12,
        num_heads: int = 3,
        mlp_ratio: float = 4.0,
        out_chans: int = 256,
        pretrain_img_size: int = 224,
    ) -> None:
        super().__init__()
        if img_size % patch_size or pretrain_img_size % patch_size:
            raise ValueError(
                f"img_size {img_size} and pretrain_img_size {pretrain_img_size} must be "
                f"multiples of patch_size {patch_size}"
            )
        self.img_size = img_size
        self.embedding_size = img_size // patch_size
        self.interm_dim = embed_dim
        self.patch_embed = PatchEmbed(patch_size, in_chans, embed_dim)
        grid = pretrain_img_size // patch_size
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, embed_dim))
        self.blocks = nn.ModuleList(Block(embed_dim, num_heads, mlp_ratio) for _ in range(depth))
        self.neck = nn.Sequential(
            nn.Conv2d(embed_dim, out_chans, kernel_size=1, bias=False),
            LayerNorm2d(out_chans),
            nn.Conv2d(out_chans, out_chans, kernel_size=3, padding=1, bias=False),
            LayerNorm2d(out_chans),
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        if x.ndim != 4 or x.shape[1:] != (3, self.img_size, self.img_size):
            raise ValueError(f"expected input [B, 3, {self.img_size}, {self.img_size}], got {list(x.shape)}")
        x = self.patch_embed(x).permute(0, 2, 3, 1)
        g = x.shape[1]
        x = x + resize_abs_pos(self.pos_embed, g)
        b, c = x.shape[0], x.shape[3]
        x = x.reshape(b, g * g, c)
        interm: list[torch.Tensor] = []
        for blk in self.blocks:
            x = blk(x)
            interm.append(x.reshape(b, g, g, c))
        return self.neck(x.reshape(b, g, g, c).permute(0, 3, 1, 2)), interm
