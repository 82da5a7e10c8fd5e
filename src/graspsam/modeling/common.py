"""Small building blocks shared by the Segment Anything backbones.

The module and attribute names here are part of the checkpoint format: the official MobileSAM and
EfficientSAM state dicts address parameters through them (e.g. ``layers.0.weight`` for SAM's MLP but
``layers.0.0.weight`` + ``fc.weight`` for EfficientSAM's), so renaming an attribute breaks loading.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from graspsam.modeling.fast_paths import fast_paths_enabled
from graspsam.modeling.fused_ops import fusable, linear_gelu

__all__ = [
    "ACTIVATIONS",
    "ConvTranspose2x2",
    "FeedForward",
    "LayerNorm2d",
    "LinearActMLP",
    "SamMLP",
    "UpscalingSequential",
    "get_activation",
]

# Both official code bases use the exact (erf) GELU, never the tanh approximation.
ACTIVATIONS: dict[str, type[nn.Module]] = {"gelu": nn.GELU, "relu": nn.ReLU}


def get_activation(name: str) -> type[nn.Module]:
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; expected one of {sorted(ACTIVATIONS)}") from None


class ConvTranspose2x2(nn.ConvTranspose2d):
    """``nn.ConvTranspose2d(in, out, kernel_size=2, stride=2)``: the x2 upsampling of SAM's decoders.

    Same parameters and keys as the plain layer. With the fast paths on it runs as one matrix
    product: the 2x2 stride-2 kernels do not overlap, so every input pixel maps to its own 2x2 output
    block, ``[B*H*W, C_in] @ [C_in, 4*C_out]``, and the blocks are interleaved by a view. oneDNN's
    deconvolution took 1.2-1.6x as long here for forward + backward (``docs/model.md``, "Performance").
    The output is channels-last, as the plain layer's is for a channels-last input.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(in_channels, out_channels, kernel_size=2, stride=2)

    def forward(self, x: torch.Tensor, output_size: list[int] | None = None) -> torch.Tensor:
        if output_size is not None or x.ndim != 4 or not fast_paths_enabled():
            return super().forward(x, output_size)
        return self._as_product(x, gelu=False)

    def forward_gelu(self, x: torch.Tensor, act: nn.Module) -> torch.Tensor:
        """``act(self(x))``; the GELU runs as the product's epilogue where :func:`fusable` allows."""
        if x.ndim != 4 or not fusable(x, act, self.weight, self.bias):
            return act(self(x))
        return self._as_product(x, gelu=True)

    def _as_product(self, x: torch.Tensor, gelu: bool) -> torch.Tensor:
        b, c, h, w = x.shape
        co = self.out_channels
        # weight [C_in, C_out, 2, 2] -> [C_in, (dy, dx, C_out)], so each product row holds one
        # pixel's 2x2 block channels-last.
        weight = self.weight.permute(0, 2, 3, 1).reshape(c, 4 * co)
        rows = x.permute(0, 2, 3, 1).reshape(b * h * w, c)
        bias = None if self.bias is None else self.bias.repeat(4)
        if gelu:
            # GELU is elementwise, so it commutes with the interleaving view below.
            y = linear_gelu(rows, weight.t(), bias)
        elif bias is None:
            y = rows @ weight
        else:
            y = torch.addmm(bias, rows, weight)
        y = y.view(b, h, w, 2, 2, co).permute(0, 1, 3, 2, 4, 5).reshape(b, 2 * h, 2 * w, co)
        return y.permute(0, 3, 1, 2)


class UpscalingSequential(nn.Sequential):
    """``nn.Sequential`` (same keys) whose ``ConvTranspose2x2`` then ``GELU`` pairs (an ``Identity``
    between them allowed) run as one fused kernel at inference: the 2M-element GELU at the end of
    SAM's mask upscaling costs as much again as its product on CPU (``fused_ops``)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        mods = list(self)
        i = 0
        while i < len(mods):
            m = mods[i]
            j = i + 1
            while j < len(mods) and type(mods[j]) is nn.Identity:
                j += 1
            if type(m) is ConvTranspose2x2 and j < len(mods) and type(mods[j]) is nn.GELU:
                x = m.forward_gelu(x, mods[j])
                i = j + 1
            else:
                x = m(x)
                i += 1
        return x


class LayerNorm2d(nn.Module):
    """LayerNorm over the channel axis of a ``[B, C, H, W]`` tensor (each pixel on its own).

    eps = 1e-6 as in SAM, MobileSAM and EfficientSAM (``nn.LayerNorm`` uses 1e-5). Written out rather
    than permuting into ``F.layer_norm`` so that the arithmetic order follows the reference (biased
    variance of the centred values), which keeps float32 results within a few ulps of it.
    """

    def __init__(self, num_channels: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num_channels))
        self.bias = nn.Parameter(torch.zeros(num_channels))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if fast_paths_enabled():
            # One fused kernel over a channels-last view: 2-4x less time than the five elementwise
            # passes below on the decoder's 64 x 256 x 256 maps, same values to ~2e-7 relative.
            # The result keeps the channels-last strides, which the following convolutions prefer.
            y = F.layer_norm(x.permute(0, 2, 3, 1), (x.shape[1],), self.weight, self.bias, self.eps)
            return y.permute(0, 3, 1, 2)
        u = x.mean(1, keepdim=True)
        s = (x - u).pow(2).mean(1, keepdim=True)
        x = (x - u) / torch.sqrt(s + self.eps)
        return self.weight[:, None, None] * x + self.bias[:, None, None]


class SamMLP(nn.Module):
    """SAM's output MLP: ``num_layers`` Linear layers with ReLU between them (keys ``layers.{i}``).

    Used for the hypernetwork and IoU heads of the SAM/MobileSAM mask decoder.
    """

    def __init__(
        self, input_dim: int, hidden_dim: int, output_dim: int, num_layers: int, sigmoid_output: bool = False
    ) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        self.num_layers = num_layers
        dims_in = [input_dim] + [hidden_dim] * (num_layers - 1)
        dims_out = [hidden_dim] * (num_layers - 1) + [output_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims_in, dims_out))
        self.sigmoid_output = sigmoid_output

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < self.num_layers - 1:
                x = F.relu(x)
        return torch.sigmoid(x) if self.sigmoid_output else x


class LinearActMLP(nn.Module):
    """EfficientSAM's MLP: ``num_layers`` x (Linear + activation) then a plain Linear ``fc``.

    Keys ``layers.{i}.0`` and ``fc``. Note the different meaning of ``num_layers`` from
    :class:`SamMLP`: here it counts the hidden (activated) layers, the output layer comes on top.
    """

    def __init__(
        self, input_dim: int, hidden_dim: int, output_dim: int, num_layers: int, act: type[nn.Module]
    ) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        dims_in = [input_dim] + [hidden_dim] * (num_layers - 1)
        self.layers = nn.ModuleList(nn.Sequential(nn.Linear(a, hidden_dim), act()) for a in dims_in)
        self.fc = nn.Linear(hidden_dim, output_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x)
        return self.fc(x)


class FeedForward(nn.Module):
    """SAM's transformer MLP block ``lin2(act(lin1(x)))`` (keys ``lin1``, ``lin2``)."""

    def __init__(self, embedding_dim: int, mlp_dim: int, act: type[nn.Module] = nn.GELU) -> None:
        super().__init__()
        self.lin1 = nn.Linear(embedding_dim, mlp_dim)
        self.lin2 = nn.Linear(mlp_dim, embedding_dim)
        self.act = act()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.lin2(self.act(self.lin1(x)))
