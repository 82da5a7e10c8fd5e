"""Convolution / linear layers with their GELU fused in, for frozen layers on CPU (a fast path).

oneDNN applies an exact (erf) GELU as the epilogue of its convolution and matmul kernels
(``torch.ops.mkldnn._convolution_pointwise`` / ``_linear_pointwise``, the kernels torch's own
Inductor emits on CPU), so the activation costs no extra pass over memory. In TinyViT's stage 0 at
1024 px a separate GELU costs about as much as the convolution before it. The results agree with
``F.gelu(F.conv2d(...))`` to float32 rounding (~1e-6; ``tests/test_modeling_speedups.py``).

These kernels have no autograd formula, so they are used only where nothing needs a gradient:
with the fast paths on (:mod:`graspsam.modeling.fast_paths`), float32 on CPU outside autocast, and
with gradients off or neither the input nor the weights requiring them. Everything else takes the
plain ``act(layer(x))``.
"""

from __future__ import annotations

import torch
from torch import nn

from graspsam.modeling.fast_paths import fast_paths_enabled

__all__ = ["conv2d_gelu", "fusable", "linear_gelu"]


def _kernels_available() -> bool:
    try:
        ops = torch.ops.mkldnn
        return bool(torch.backends.mkldnn.is_available()) and all(
            hasattr(ops, name) for name in ("_convolution_pointwise", "_linear_pointwise")
        )
    except (AttributeError, RuntimeError):  # a build without oneDNN
        return False


_AVAILABLE = _kernels_available()


def fusable(x: torch.Tensor, act: nn.Module, *params: torch.Tensor | None) -> bool:
    """Whether ``act(layer(x))`` may run as one fused kernel (see the module docstring)."""
    if not (_AVAILABLE and fast_paths_enabled()):
        return False
    if type(act) is not nn.GELU or act.approximate != "none":
        return False
    if x.device.type != "cpu" or x.dtype != torch.float32 or torch.is_autocast_enabled("cpu"):
        return False
    needs_grad = x.requires_grad or any(p is not None and p.requires_grad for p in params)
    return not (torch.is_grad_enabled() and needs_grad)


def conv2d_gelu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride: tuple[int, ...],
                padding: tuple[int, ...], dilation: tuple[int, ...], groups: int) -> torch.Tensor:
    """``F.gelu(F.conv2d(x, weight, bias, stride, padding, dilation, groups))`` in one kernel."""
    return torch.ops.mkldnn._convolution_pointwise(
        x, weight, bias, list(padding), list(stride), list(dilation), groups, "gelu", [None], "none"
    )


def linear_gelu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``F.gelu(F.linear(x, weight, bias))`` in one kernel."""
    return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "gelu", [None], "none")
