"""TinyViT's convolutional parts (MobileSAM's image encoder): the fused Conv+BN, patch embedding, MBConv
blocks, patch merging and the convolutional first stage.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from graspsam.modeling.fast_paths import fast_paths_enabled
from graspsam.modeling.fused_ops import conv2d_gelu, fusable

# Target size of one strip of a frozen MBConv's expanded map (see ``MBConv._strip_rows``).
MBCONV_STRIP_BYTES = 8 * 2**20



class Conv2dBN(nn.Sequential):
    """Conv2d without bias followed by BatchNorm2d (keys ``c`` and ``bn``)."""

    def __init__(
        self,
        in_chans: int,
        out_chans: int,
        kernel_size: int = 1,
        stride: int = 1,
        padding: int = 0,
        groups: int = 1,
        bn_weight_init: float = 1.0,
    ) -> None:
        super().__init__()
        self.add_module(
            "c", nn.Conv2d(in_chans, out_chans, kernel_size, stride, padding, groups=groups, bias=False)
        )
        bn = nn.BatchNorm2d(out_chans)
        nn.init.constant_(bn.weight, bn_weight_init)
        nn.init.zeros_(bn.bias)
        self.add_module("bn", bn)
        # Folded (weight, bias) and the state they were computed from; plain attributes, so the
        # state dict keeps the official ``c``/``bn`` keys.
        self._folded: tuple[torch.Tensor, torch.Tensor] | None = None
        self._folded_key: tuple | None = None

    def _sources(self) -> tuple[torch.Tensor, ...]:
        bn = self.bn
        return (self.c.weight, bn.weight, bn.bias, bn.running_mean, bn.running_var)  # type: ignore[return-value]

    def folded(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Conv weight and bias with the (eval-mode) BatchNorm folded in, cached.

        The cache is keyed on every source tensor's storage and version counter, so loading a state
        dict (in-place copy), ``.to()``, a deep copy or any in-place edit of the weights or BN
        statistics recomputes it.
        """
        key = tuple((t.data_ptr(), t._version, t.dtype, t.device) for t in self._sources())
        if self._folded is None or key != self._folded_key:
            # Ordinary tensors even when first called under inference_mode: a later training step
            # saves the weight for the backward pass, which inference tensors cannot be.
            with torch.inference_mode(False), torch.no_grad():
                w, gamma, beta, mean, var = self._sources()
                s = gamma / torch.sqrt(var + self.bn.eps)
                self._folded = (w * s.view(-1, 1, 1, 1), beta - mean * s)
            self._folded_key = key
        return self._folded

    def _foldable(self) -> bool:
        # Folding is exact algebra for a BN in eval mode; only frozen layers use it, so gradients of
        # trainable Conv/BN parameters (if anyone unfreezes them) still flow the ordinary way.
        return (
            fast_paths_enabled()
            and not self.bn.training
            and self.bn.track_running_stats
            and not any(t.requires_grad for t in self._sources())
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self._foldable():
            w, b = self.folded()
            c = self.c
            return F.conv2d(x, w, b, c.stride, c.padding, c.dilation, c.groups)
        return self.bn(self.c(x))

    def forward_act(self, x: torch.Tensor, act: nn.Module) -> torch.Tensor:
        """``act(self(x))``; a frozen layer followed by GELU runs as one fused kernel on CPU."""
        if self._foldable() and fusable(x, act):
            w, b = self.folded()
            c = self.c
            return conv2d_gelu(x, w, b, c.stride, c.padding, c.dilation, c.groups)
        return act(self(x))



class PatchEmbed(nn.Module):
    """Stem: two 3x3 stride-2 Conv-BN with a GELU between them (downsamples by 4)."""

    def __init__(self, in_chans: int, embed_dim: int) -> None:
        super().__init__()
        self.seq = nn.Sequential(
            Conv2dBN(in_chans, embed_dim // 2, 3, 2, 1),
            nn.GELU(),
            Conv2dBN(embed_dim // 2, embed_dim, 3, 2, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv1, act, conv2 = self.seq
        return conv2(conv1.forward_act(x, act))



class MBConv(nn.Module):
    """Inverted residual: 1x1 expand, 3x3 depthwise, 1x1 project, residual, then GELU."""

    def __init__(self, dim: int, expand_ratio: float) -> None:
        super().__init__()
        hidden = int(dim * expand_ratio)
        self.conv1 = Conv2dBN(dim, hidden)
        self.act1 = nn.GELU()
        self.conv2 = Conv2dBN(hidden, hidden, 3, 1, 1, groups=hidden)
        self.act2 = nn.GELU()
        # Zero-initialised last BN: a fresh block starts as (GELU of) the identity.
        self.conv3 = Conv2dBN(hidden, dim, bn_weight_init=0.0)
        self.act3 = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rows = self._strip_rows(x)
        if rows is not None:
            return self._forward_in_row_strips(x, rows)
        y = self.conv1.forward_act(x, self.act1)
        y = self.conv2.forward_act(y, self.act2)
        y = self.conv3(y)
        return self.act3(y + x)

    def _strip_rows(self, x: torch.Tensor) -> int | None:
        """Rows per strip when the frozen block should run in horizontal strips, else None.

        At 1024 px the expanded map is ``[B, 256, 256, 256]``: 64 MiB per image, above glibc's largest
        mmap threshold, so each of the block's two intermediates comes from fresh pages and is
        page-faulted in at every call. In strips of ~8 MiB the intermediates are reused heap memory;
        stage 0 then costs about half (measured 65 -> 34 ms per block, 2 threads). Exact: the 1x1
        convolutions are per pixel and the depthwise 3x3 gets a one-row halo, so the output is
        identical. Only for frozen (foldable) layers on CPU with nothing needing a gradient.
        """
        if x.ndim != 4 or x.device.type != "cpu":
            return None
        dw = self.conv2.c
        if (dw.kernel_size, dw.stride, dw.padding) != ((3, 3), (1, 1), (1, 1)):
            return None
        if not all(c._foldable() for c in (self.conv1, self.conv2, self.conv3)):
            return None
        if torch.is_grad_enabled() and x.requires_grad:
            return None
        hidden = self.conv1.c.out_channels
        row_bytes = x.shape[0] * hidden * x.shape[3] * x.element_size()
        rows = max(4, MBCONV_STRIP_BYTES // max(row_bytes, 1))
        return rows if rows < x.shape[2] else None

    def _forward_in_row_strips(self, x: torch.Tensor, rows: int) -> torch.Tensor:
        w2, b2 = self.conv2.folded()
        conv2 = self.conv2.c
        h = x.shape[2]
        out = torch.empty_like(x)
        for r0 in range(0, h, rows):
            r1 = min(h, r0 + rows)
            a0, a1 = max(0, r0 - 1), min(h, r1 + 1)
            y = self.conv1.forward_act(x[:, :, a0:a1], self.act1)
            # The image border's zero padding, where there is no neighbouring strip to borrow from.
            y = F.pad(y, (0, 0, int(a0 == r0), int(a1 == r1)))
            if fusable(y, self.act2):
                y = conv2d_gelu(y, w2, b2, (1, 1), (0, 1), conv2.dilation, conv2.groups)
            else:
                y = self.act2(F.conv2d(y, w2, b2, 1, (0, 1), conv2.dilation, conv2.groups))
            out[:, :, r0:r1] = self.act3(self.conv3(y) + x[:, :, r0:r1])
        return out



class PatchMerging(nn.Module):
    """Conv downsampler between stages: 1x1, 3x3 depthwise (``stride``), 1x1; returns tokens.

    Accepts a ``[B, C, H, W]`` map or ``[B, H*W, C]`` tokens (row-major) of ``input_resolution``.
    """

    def __init__(self, input_resolution: int, dim: int, out_dim: int, stride: int) -> None:
        super().__init__()
        self.input_resolution = input_resolution
        self.act = nn.GELU()
        self.conv1 = Conv2dBN(dim, out_dim)
        self.conv2 = Conv2dBN(out_dim, out_dim, 3, stride, 1, groups=out_dim)
        self.conv3 = Conv2dBN(out_dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim == 3:
            r = self.input_resolution
            x = x.view(x.shape[0], r, r, -1).permute(0, 3, 1, 2)
        x = self.conv1.forward_act(x, self.act)
        x = self.conv2.forward_act(x, self.act)
        x = self.conv3(x)
        return x.flatten(2).transpose(1, 2)



class ConvLayer(nn.Module):
    """Stage 0: MBConv blocks on a ``[B, C, H, W]`` map, then the merge (output is tokens)."""

    def __init__(self, dim: int, depth: int, expand_ratio: float, downsample: PatchMerging | None) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(MBConv(dim, expand_ratio) for _ in range(depth))
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for blk in self.blocks:
            x = blk(x)
        if self.downsample is not None:
            x = self.downsample(x)
        return x
