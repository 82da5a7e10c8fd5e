"""Convolution / linear layers with their GELU fused in, for frozen layers on CPU (a fast path).

oneDNN applies an exact (erf) GELU as the epilogue of its convolution and matmul kernels
(``torch.ops.mkldnn._convolution_pointwise`` / ``_linear_pointwise``, the kernels torch's own
Inductor emits on CPU), so the activation costs no extra pass over memory. In TinyViT's stage 0 at
1024 px a separate GELU costs about as much as the convolution before it. The results agree with
``F.gelu(F.conv2d(...))`` to float32 rounding (~1e-6; ``tests/test_modeling_speedups.py``).

These kernels have no autograd formula, so they are used only where nothing needs a gradient:
with the fast paths on (:mod:`graspsam.modeling.fast_paths`), on CPU, for float32 tensors (under
bfloat16 autocast also bfloat16 ones; both are cast to bfloat16 first, as autocast casts a conv or
linear, where the CPU has oneDNN's bfloat16 kernels), and with gradients off or neither the input
nor the weights requiring them. Everything else takes the plain ``act(layer(x))``.
"""

from __future__ import annotations

import torch
from torch import nn

from graspsam.modeling.fast_paths import fast_paths_enabled

__all__ = ["bf16_emulated_reason", "conv2d_gelu", "cpu_bf16_supported", "fusable", "linear_gelu"]


def _kernels_available() -> bool:
    try:
        ops = torch.ops.mkldnn
        return bool(torch.backends.mkldnn.is_available()) and all(
            hasattr(ops, name) for name in ("_convolution_pointwise", "_linear_pointwise")
        )
    except (AttributeError, RuntimeError):  # a build without oneDNN
        return False


def cpu_bf16_supported() -> bool:
    """Whether this CPU has oneDNN's bfloat16 kernels (AVX512 BW/VL/DQ, AVX-NE-CONVERT or AMX).

    Without them oneDNN refuses its bfloat16 kernels, while autocast's own conv / linear still run in
    bfloat16, emulated and many times slower than float32."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def bf16_emulated_reason(device: str | torch.device) -> str | None:
    """Why bfloat16 autocast on ``device`` would be emulated (a CPU without bfloat16 units), else None."""
    if torch.device(device).type != "cpu" or cpu_bf16_supported():
        return None
    return ("this CPU has no bfloat16 units (AVX512-BF16 / AMX): bfloat16 would be emulated, many times "
            "slower than float32")


_AVAILABLE = _kernels_available()
BF16_AVAILABLE = _AVAILABLE and cpu_bf16_supported()


def _autocast_dtype(x: torch.Tensor) -> torch.dtype | None:
    """The dtype CPU autocast would run a conv / linear in, or None outside autocast."""
    if x.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
        return torch.get_autocast_dtype("cpu")
    return None


def fusable(x: torch.Tensor, act: nn.Module, *params: torch.Tensor | None) -> bool:
    """Whether ``act(layer(x))`` may run as one fused kernel (see the module docstring)."""
    if not (_AVAILABLE and fast_paths_enabled()):
        return False
    if type(act) is not nn.GELU or act.approximate != "none":
        return False
    if x.device.type != "cpu":
        return False
    autocast = _autocast_dtype(x)
    if autocast not in (None, torch.bfloat16) or (autocast is torch.bfloat16 and not BF16_AVAILABLE):
        return False
    # Under bfloat16 autocast the previous layer's output is already bfloat16.
    if x.dtype != torch.float32 and not (autocast is torch.bfloat16 and x.dtype == torch.bfloat16):
        return False
    needs_grad = x.requires_grad or any(p is not None and p.requires_grad for p in params)
    return not (torch.is_grad_enabled() and needs_grad)


def _as_autocast(*tensors: torch.Tensor | None) -> list[torch.Tensor | None]:
    # Under bfloat16 autocast, conv2d and linear run in bfloat16: cast as autocast would have.
    dtype = _autocast_dtype(tensors[0])
    if dtype is None:
        return list(tensors)
    return [None if t is None else t.to(dtype) for t in tensors]


def conv2d_gelu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride: tuple[int, ...],
                padding: tuple[int, ...], dilation: tuple[int, ...], groups: int) -> torch.Tensor:
    """``F.gelu(F.conv2d(x, weight, bias, stride, padding, dilation, groups))`` in one kernel."""
    x, weight, bias = _as_autocast(x, weight, bias)
    return torch.ops.mkldnn._convolution_pointwise(
        x, weight, bias, list(padding), list(stride), list(dilation), groups, "gelu", [None], "none"
    )


def linear_gelu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``F.gelu(F.linear(x, weight, bias))`` in one kernel."""
    x, weight, bias = _as_autocast(x, weight, bias)
    return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "gelu", [None], "none")
