"""Opt-in int8 inference on CPU: the image encoder's linear layers, dynamically quantised.

``quantize_encoder_linears(model)`` replaces every ``nn.Linear`` of ``model.sam.image_encoder`` (the
attention projections and MLPs of TinyViT / ViT) by torch's dynamically quantised linear layer
(``torch.ao.quantization.quantize_dynamic``): int8 weights, activations quantised per call, int8
matrix products (fbgemm / x86 kernels, VNNI where the CPU has it), float32 in and out. Everything
else (convolutions, norms, the adapter, the prompt encoder and both decoders) stays float32.

Only the encoder: quantising the decoders' linear layers as well was measured slower per prompt
(each product is small and the activations are re-quantised every call) and moved the top-1 grasp
to another place on the image; the encoder alone gave the speed-up with the smaller deviation
(``docs/inference.md``, "Speed levers tried"). The outputs are not float32-exact: this is a mode to
choose, never a default. Inference only: the quantised layers have no gradient. It is built on
``torch.ao.quantization``, which torch has marked deprecated in favour of torchao (still shipped and
working in torch 2.13, where this was measured).
"""

from __future__ import annotations

import warnings

import torch
from torch import nn

__all__ = ["is_quantized", "quantization_unavailable_reason", "quantize_encoder_linears"]


def quantization_unavailable_reason() -> str | None:
    """Why int8 dynamic quantisation cannot run in this torch build, or None when it can."""
    engines = [e for e in torch.backends.quantized.supported_engines if e != "none"]
    if not engines:
        return "this torch build has no quantised CPU kernels (torch.backends.quantized.supported_engines)"
    return None


def is_quantized(model: nn.Module) -> bool:
    """Whether ``model`` holds dynamically quantised linear layers."""
    from torch.ao.nn.quantized.dynamic import Linear as DynamicLinear

    return any(isinstance(m, DynamicLinear) for m in model.modules())


def quantize_encoder_linears(model: nn.Module) -> int:
    """Quantise the ``nn.Linear`` layers of ``model.sam.image_encoder`` to int8 in place; returns how
    many (0 if it already was). The model must be on the CPU; forward hooks on those layers (LoRA's)
    are carried over."""
    from torch.ao.quantization import quantize_dynamic

    reason = quantization_unavailable_reason()
    if reason:
        raise RuntimeError(f"int8 quantisation is unavailable: {reason}")
    encoder = getattr(getattr(model, "sam", None), "image_encoder", None)
    if not isinstance(encoder, nn.Module):
        raise TypeError(
            f"int8 quantisation needs a GraspSAM with sam.image_encoder, got {type(model).__name__}"
        )
    devices = {p.device.type for p in encoder.parameters()}
    if devices - {"cpu"}:
        raise ValueError(f"int8 quantisation runs on the CPU only; the image encoder is on {sorted(devices)}")
    if is_quantized(encoder):
        return 0  # already done (a predictor built again on the same model)
    names = {n for n, m in encoder.named_modules() if type(m) is nn.Linear}
    hooks = {n: len(m._forward_hooks) for n, m in encoder.named_modules() if n in names}
    with warnings.catch_warnings():
        # torch marks its eager quantisation API deprecated (torchao is its successor) and warns on
        # every conversion; the API and its kernels are what this torch ships (docs/inference.md).
        warnings.filterwarnings("ignore", message=r".*(torch\.ao\.quantization|quantize_per_tensor).*")
        quantize_dynamic(encoder, names, dtype=torch.qint8, inplace=True)
    swapped = dict(encoder.named_modules())
    for n, count in hooks.items():
        # torch carries a swapped module's hooks over; an adapter's update silently lost would be
        # a different model, so it is checked rather than assumed.
        if len(swapped[n]._forward_hooks) != count:
            raise RuntimeError(f"quantising {n} dropped its forward hooks (an adapter's update)")
    return len(names)
