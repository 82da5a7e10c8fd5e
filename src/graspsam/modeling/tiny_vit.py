"""TinyViT image encoder as configured by MobileSAM (TinyViT-5M at 1024 px).

Re-implemented from the architecture description in ``notes/weights_backbones.md`` §2.1; module
names follow the official checkpoint (``patch_embed.seq``, ``layers.{i}.blocks.{j}``, ``neck``...).

Data flow at 1024 px (MobileSAM): stem /4 -> 256², stage 0 (MBConv) + merge /2 -> 128², stage 1
(attention, window 7) + merge /2 -> 64², stage 2 (window 14) + merge with **stride 1** -> 64²,
stage 3 (window 7) -> neck -> ``[B, 256, 64, 64]``. The official code picks the stride-1 merge by
testing ``out_dim in (320, 448, 576)``; here it is the explicit ``merge_strides`` argument, which
also makes tiny test configurations possible.

Deviation from the official class, on purpose: the relative-position bias is always gathered from
``attention_biases`` (the official module caches it in ``eval()`` as ``self.ab``, which goes stale if
the weights change after ``eval()`` was called; the numbers are identical otherwise).
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from graspsam.modeling.common import LayerNorm2d
from graspsam.modeling.fast_paths import fast_paths_enabled
from graspsam.modeling.fused_ops import fusable, linear_gelu
from graspsam.modeling.tiny_vit_convs import Conv2dBN, ConvLayer, PatchEmbed, PatchMerging

__all__ = ["TinyViT"]


def relative_bias_index(window_size: int) -> tuple[torch.Tensor, int]:
    idx, n = _relative_bias_index(window_size)
    # torch.tensor (not from_numpy) so that a surrounding ``torch.device(...)`` context applies.
    return torch.tensor(idx, dtype=torch.long), n


@functools.lru_cache(maxsize=8)
def _relative_bias_index(window_size: int) -> tuple[np.ndarray, int]:
    """Index of the learned bias for every (query, key) pair of a ``window_size``² window.

    Pairs with the same absolute offset (|dy|, |dx|) share one bias; offset ids are assigned in
    first-seen order while enumerating positions row-major, which is the order the official
    ``attention_biases`` columns are stored in. Returns ``(idx [N, N], number of offsets)``.
    """
    points = list(itertools.product(range(window_size), range(window_size)))
    offsets: dict[tuple[int, int], int] = {}
    idxs = []
    for p1 in points:
        for p2 in points:
            off = (abs(p1[0] - p2[0]), abs(p1[1] - p2[1]))
            if off not in offsets:
                offsets[off] = len(offsets)
            idxs.append(offsets[off])
    n = len(points)
    arr = np.array(idxs, dtype=np.int64).reshape(n, n)
    arr.flags.writeable = False  # shared by the cache
    return arr, len(offsets)


class Attention(nn.Module):
    """Windowed multi-head attention with LayerNorm inside and a learned relative-position bias.

    ``qkv`` output is laid out per head (head0 q,k,v | head1 q,k,v | ...), not [Q|K|V]: anything
    that slices it (LoRA on q/v only) must respect that.
    """

    def __init__(self, dim: int, num_heads: int, window_size: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.key_dim = dim // num_heads  # attn_ratio = 1 in TinyViT blocks: value dim == key dim
        self.scale = self.key_dim**-0.5
        self.norm = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        idx, num_offsets = relative_bias_index(window_size)
        self.attention_biases = nn.Parameter(torch.zeros(num_heads, num_offsets))
        # Derived from window_size alone, so not saved (the official file does not hold it either).
        self.register_buffer("attention_bias_idxs", idx, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        x = self.norm(x)
        if fast_paths_enabled():
            # One layout copy for q, k and v together (each product would otherwise copy its strided
            # operand), and the scale on q ([n, d]) rather than on the [n, n] scores.
            qkv = self.qkv(x).view(b, n, self.num_heads, 3, self.key_dim)
            q, k, v = qkv.permute(3, 0, 2, 1, 4).contiguous().unbind(0)
            bias = self.attention_biases[:, self.attention_bias_idxs]  # [heads, n, n]
            # bias + q k^T in one kernel; measured faster than adding a broadcast bias afterwards.
            attn = torch.baddbmm(
                bias.expand(b, -1, -1, -1).reshape(-1, n, n),
                (q * self.scale).view(-1, n, self.key_dim),
                k.view(-1, n, self.key_dim).transpose(1, 2),
            ).view(b, self.num_heads, n, n)
        else:
            qkv = self.qkv(x).view(b, n, self.num_heads, 3 * self.key_dim)
            q, k, v = qkv.permute(0, 2, 1, 3).split(self.key_dim, dim=3)
            attn = (q @ k.transpose(-2, -1)) * self.scale + self.attention_biases[:, self.attention_bias_idxs]
        attn = attn.softmax(dim=-1)
        x = (attn @ v).transpose(1, 2).reshape(b, n, -1)
        return self.proj(x)


class Mlp(nn.Module):
    """Pre-norm MLP (the LayerNorm lives inside, key ``norm``)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(x)
        # type() check: an int8-quantised fc1 (modeling.quantization) has no float weight to fuse.
        if type(self.fc1) is nn.Linear and fusable(x, self.act, self.fc1.weight, self.fc1.bias):
            return self.fc2(linear_gelu(x, self.fc1.weight, self.fc1.bias))
        return self.fc2(self.act(self.fc1(x)))


class TinyViTBlock(nn.Module):
    """``x + WindowAttn(x)`` -> depthwise 3x3 Conv-BN (no residual) -> ``x + Mlp(x)``.

    Windows are not shifted. The map is zero-padded at the bottom/right to a multiple of the window
    (the zeros then pass through the attention's LayerNorm and act as keys, as in the reference), and
    cropped back afterwards.
    """

    def __init__(
        self,
        dim: int,
        resolution: int,
        num_heads: int,
        window_size: int,
        mlp_ratio: float,
        local_conv_size: int,
    ) -> None:
        super().__init__()
        self.resolution = resolution
        self.window_size = window_size
        self.attn = Attention(dim, num_heads, window_size)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.local_conv = Conv2dBN(dim, dim, local_conv_size, 1, local_conv_size // 2, groups=dim)

    def _window_attention(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        h = w = self.resolution
        ws = self.window_size
        if h == ws and w == ws:
            return self.attn(x)
        x = x.view(b, h, w, c)
        pad_b, pad_r = (ws - h % ws) % ws, (ws - w % ws) % ws
        if pad_b or pad_r:
            x = F.pad(x, (0, 0, 0, pad_r, 0, pad_b))
        ph, pw = h + pad_b, w + pad_r
        nh, nw = ph // ws, pw // ws
        x = x.view(b, nh, ws, nw, ws, c).transpose(2, 3).reshape(b * nh * nw, ws * ws, c)
        x = self.attn(x)
        x = x.view(b, nh, nw, ws, ws, c).transpose(2, 3).reshape(b, ph, pw, c)
        return x[:, :h, :w].reshape(b, n, c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        if n != self.resolution**2:
            raise ValueError(f"TinyViTBlock expects {self.resolution}² tokens, got {n}")
        x = x + self._window_attention(x)
        r = self.resolution
        if fast_paths_enabled():
            # Row-major tokens already are a channels-last map: the depthwise conv reads and writes
            # NHWC without the two layout copies, and its backward avoids oneDNN's slow NCHW
            # depthwise path (the local conv's forward + backward at stage 1: 115 -> 17 ms, 1 thread).
            x = self.local_conv(x.view(b, r, r, c).permute(0, 3, 1, 2))
            x = x.permute(0, 2, 3, 1).reshape(b, n, c)
        else:
            x = x.transpose(1, 2).reshape(b, c, r, r)
            x = self.local_conv(x)
            x = x.view(b, c, n).transpose(1, 2)
        return x + self.mlp(x)


class BasicLayer(nn.Module):
    """Stages 1-3: TinyViT blocks on tokens, then an optional merge."""

    def __init__(
        self,
        dim: int,
        resolution: int,
        depth: int,
        num_heads: int,
        window_size: int,
        mlp_ratio: float,
        local_conv_size: int,
        downsample: PatchMerging | None,
    ) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            TinyViTBlock(dim, resolution, num_heads, window_size, mlp_ratio, local_conv_size)
            for _ in range(depth)
        )
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for blk in self.blocks:
            x = blk(x)
        if self.downsample is not None:
            x = self.downsample(x)
        return x


class TinyViT(nn.Module):
    """TinyViT image encoder returning ``(embedding [B, out_chans, S/16, S/16], interm)``.

    ``interm`` holds one tensor, the output of ``layers[1]`` after its merge, as ``[B, S/16, S/16,
    embed_dims[2]]`` (channels-last), the feature GraspSAM fuses into its decoder.

    Args:
        img_size: square input side S (1024 for MobileSAM).
        embed_dims, depths, num_heads, window_sizes: per stage (stage 0 is convolutional; its
            ``num_heads``/``window_sizes`` entries are unused but kept so the lists line up).
        merge_strides: stride of the merge after stages 0..len-2; MobileSAM uses (2, 2, 1) so
            that the output is S/16.
        classification_head: keep the unused ImageNet ``norm_head``/``head`` so the module's keys
            equal the official checkpoint's. ``False`` drops them (321,640 parameters for TinyViT-5M);
            the loader then skips those checkpoint keys (see ``weights.OPTIONAL_KEYS``).
    """

    def __init__(
        self,
        img_size: int = 1024,
        in_chans: int = 3,
        embed_dims: Sequence[int] = (64, 128, 160, 320),
        depths: Sequence[int] = (2, 2, 6, 2),
        num_heads: Sequence[int] = (2, 4, 5, 10),
        window_sizes: Sequence[int] = (7, 7, 14, 7),
        merge_strides: Sequence[int] = (2, 2, 1),
        mlp_ratio: float = 4.0,
        mbconv_expand_ratio: float = 4.0,
        local_conv_size: int = 3,
        out_chans: int = 256,
        num_classes: int = 1000,
        classification_head: bool = True,
    ) -> None:
        super().__init__()
        n = len(embed_dims)
        if not (len(depths) == len(num_heads) == len(window_sizes) == n and len(merge_strides) == n - 1):
            raise ValueError(
                "embed_dims, depths, num_heads, window_sizes need one entry per stage, "
                "merge_strides one fewer"
            )
        if n < 3:
            raise ValueError("TinyViT needs at least 3 stages (the interm feature is stage 1's output)")
        if img_size % 4:
            raise ValueError(f"img_size must be a multiple of 4, got {img_size}")
        self.img_size = img_size
        self.patch_embed = PatchEmbed(in_chans, embed_dims[0])
        res = img_size // 4
        layers: list[nn.Module] = []
        for i in range(n):
            down = None
            if i < n - 1:
                down = PatchMerging(res, embed_dims[i], embed_dims[i + 1], merge_strides[i])
            if i == 0:
                layers.append(ConvLayer(embed_dims[0], depths[0], mbconv_expand_ratio, down))
            else:
                layers.append(
                    BasicLayer(
                        embed_dims[i],
                        res,
                        depths[i],
                        num_heads[i],
                        window_sizes[i],
                        mlp_ratio,
                        local_conv_size,
                        down,
                    )
                )
            if i < n - 1:
                res = (res - 1) // merge_strides[i] + 1  # 3x3 conv, padding 1
            if i == 1:
                self.interm_resolution = res
        self.layers = nn.ModuleList(layers)
        self.embedding_size = res
        if res * 16 != img_size:
            raise ValueError(
                f"this configuration gives a {res}² embedding for a {img_size}² input; "
                f"SAM decoders need S/16 = {img_size // 16}"
            )
        self.interm_dim = embed_dims[2]
        if classification_head:
            self.norm_head = nn.LayerNorm(embed_dims[-1])
            self.head = nn.Linear(embed_dims[-1], num_classes)
        self.neck = nn.Sequential(
            nn.Conv2d(embed_dims[-1], out_chans, kernel_size=1, bias=False),
            LayerNorm2d(out_chans),
            nn.Conv2d(out_chans, out_chans, kernel_size=3, padding=1, bias=False),
            LayerNorm2d(out_chans),
        )
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        # Random-init only matters for tests and from-scratch use; this mirrors the usual ViT init.
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        if x.ndim != 4 or x.shape[1:] != (3, self.img_size, self.img_size):
            raise ValueError(f"expected input [B, 3, {self.img_size}, {self.img_size}], got {list(x.shape)}")
        if fast_paths_enabled():
            # The convolutional stem and stage 0 run channels-last: oneDNN takes NHWC directly (NCHW
            # 1x1 convs fall back to im2col + GEMM), and the merge's hand-over to tokens is a view.
            x = x.contiguous(memory_format=torch.channels_last)
        x = self.patch_embed(x)
        x = self.layers[0](x)
        interm: list[torch.Tensor] = []
        for i in range(1, len(self.layers)):
            x = self.layers[i](x)
            if i == 1:
                interm.append(x.view(x.shape[0], self.interm_resolution, self.interm_resolution, -1))
        b, _, c = x.shape
        x = x.view(b, self.embedding_size, self.embedding_size, c).permute(0, 3, 1, 2)
        return self.neck(x), interm
