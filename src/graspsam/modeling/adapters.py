"""Parameter-efficient adapters for the frozen SAM image encoders: Rein, LoRA, or none.

An adapter never changes the frozen encoder's modules or state-dict keys. It attaches forward hooks
to the encoder's blocks (Rein) or to its attention ``qkv`` projections (LoRA) and keeps its own
parameters in its own module. The official checkpoint therefore loads into the encoder unchanged,
and the adapter's weights are saved under their own prefix.

Where the adapters go, per backbone (key names fixed by the official checkpoints):

* EfficientSAM ViT (``image_encoder.blocks.{i}``): Rein after each of the 12 blocks, one set of
  full-rank tokens ``[12, 100, C]``.
* MobileSAM TinyViT (``image_encoder.layers.{1,2,3}.blocks.{i}``): Rein after every attention block
  (2 + 6 + 2), before the stage's PatchMerging; one low-rank token set per stage (C = 128, 160, 320)
  because the width changes between stages. The MBConv stage 0 gets none.
* LoRA: on every ``attn.qkv`` Linear of the encoder (12 for ViT, 10 for TinyViT).

Rein (Wei et al., "Stronger, Fewer, & Superior", CVPR 2024), re-implemented from the paper and the
project notes. For a block output ``f`` (any shape ``[..., C]``) and the layer's tokens
``T in R^{m x C}``::

    S     = softmax(f T^T / sqrt(C))                # over the m tokens
    delta = S[..., 1:] @ W_t2f(T[1:])               # token 0 is a "sink": in the softmax, no value
    f    <- f + scale * W_delta(delta + f)          # scale is learnable, starts at 1e-3

The low-rank variant stores ``T_l = A_l @ B_l`` with ``A: [L, m, r]``, ``B: [L, r, C]``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from .fast_paths import fast_paths_enabled

ADAPTER_KINDS = ("rein", "lora", "none")
REIN_VARIANTS = ("auto", "full", "low_rank")


class Rein(nn.Module):
    """Rein tokens and the two shared projections for ``num_layers`` blocks of width ``dim``.

    ``rank=None`` stores full-rank tokens ``[L, m, C]``; an int stores the low-rank factors.
    Names (``learnable_tokens``, ``mlp_token2feat``, ``mlp_delta_f``, ``scale``) follow Rein's so
    the parameters are recognisable; Rein's Mask2Former query-linking layers (``transform``,
    ``merge``) are left out: GraspSAM never calls them, so they would only be dead weights.
    """

    def __init__(
        self,
        num_layers: int,
        dim: int,
        num_tokens: int = 100,
        rank: int | None = None,
        patch_size: int = 16,
        scale_init: float = 1e-3,
    ) -> None:
        super().__init__()
        if num_layers < 1 or dim < 1:
            raise ValueError(f"Rein needs num_layers >= 1 and dim >= 1, got {num_layers}, {dim}")
        if num_tokens < 2:
            # token 0 only absorbs attention; with fewer than 2 tokens the adapter adds nothing.
            raise ValueError(f"Rein needs num_tokens >= 2 (token 0 is a sink), got {num_tokens}")
        if rank is not None and rank < 1:
            raise ValueError(f"Rein rank must be >= 1 or None (full rank), got {rank}")
        self.num_layers, self.dim, self.num_tokens, self.rank = num_layers, dim, num_tokens, rank
        if rank is None:
            self.learnable_tokens = nn.Parameter(torch.empty(num_layers, num_tokens, dim))
            # Rein's ViT init: uniform with the Xavier bound of a patch-embedding fan-in.
            bound = math.sqrt(6.0 / (3 * patch_size * patch_size + dim))
            nn.init.uniform_(self.learnable_tokens, -bound, bound)
        else:
            self.learnable_tokens_a = nn.Parameter(torch.empty(num_layers, num_tokens, rank))
            self.learnable_tokens_b = nn.Parameter(torch.empty(num_layers, rank, dim))
            bound = math.sqrt(6.0 / (3 * patch_size * patch_size + math.sqrt(dim * rank)))
            nn.init.uniform_(self.learnable_tokens_a, -bound, bound)
            nn.init.uniform_(self.learnable_tokens_b, -bound, bound)
        self.mlp_token2feat = nn.Linear(dim, dim)
        self.mlp_delta_f = nn.Linear(dim, dim)
        self.scale = nn.Parameter(torch.tensor(float(scale_init)))

    def tokens(self, layer: int) -> torch.Tensor:
        """The ``[m, C]`` tokens of one layer."""
        if self.rank is None:
            return self.learnable_tokens[layer]
        return self.learnable_tokens_a[layer] @ self.learnable_tokens_b[layer]

    def forward(self, feats: torch.Tensor, layer: int) -> torch.Tensor:
        if feats.shape[-1] != self.dim:
            raise ValueError(f"Rein of width {self.dim} got features with {feats.shape[-1]} channels")
        tokens = self.tokens(layer).to(feats.dtype)
        if not fast_paths_enabled():
            attn = torch.softmax((feats @ tokens.t()) * self.dim**-0.5, dim=-1)
            delta = attn[..., 1:] @ self.mlp_token2feat(tokens[1:])
            return feats + self.scale * self.mlp_delta_f(delta + feats)
        # Same function, rearranged so that the [N, C] features meet only three matrix products:
        #   f + s * W(f + P V0) + s * b  =  f + f (s W^T) + P (s (V0 W^T + b))
        # where V0 is the token values with a zero row for the sink token, and the bias moves into
        # the small [m, C] matrix because every row of P sums to 1. The [C, C] and [m, C] operands
        # are computed with ordinary autograd; _ReinUpdate does the [N, *] work by hand.
        values = self.mlp_token2feat(tokens[1:])
        values = torch.cat([values.new_zeros(1, values.shape[1]), values])
        w_delta = self.mlp_delta_f.weight.to(feats.dtype)
        scale = self.scale.to(feats.dtype)
        w_feat = scale * w_delta.t()
        w_token = scale * torch.addmm(self.mlp_delta_f.bias.to(feats.dtype), values, w_delta.t())
        f2 = feats.reshape(-1, self.dim)
        if torch.is_autocast_enabled(feats.device.type):
            # Under autocast the products below would change dtype mid-way; keep autograd's path.
            attn = torch.softmax((f2 @ tokens.t()) * self.dim**-0.5, dim=-1)
            return (f2 + f2 @ w_feat + attn @ w_token).view(feats.shape)
        out = _ReinUpdate.apply(f2, tokens.t(), w_feat, w_token, self.dim**-0.5)
        return out.view(feats.shape)


class _ReinUpdate(torch.autograd.Function):
    """``f + f @ w_feat + softmax(c * f @ tokens_t) @ w_token`` for ``f [N, C]``, with a hand-written
    backward: five products over ``N`` and one softmax backward, no other pass over ``[N, C]``
    (autograd's version of the unfused update allocates and reads several ``[N, C]`` temporaries).
    Saves ``f`` and the ``[N, m]`` attention only."""

    @staticmethod
    def forward(ctx, f, tokens_t, w_feat, w_token, c):  # type: ignore[override]
        attn = torch.softmax(torch.addmm(f.new_zeros(()), f, tokens_t, beta=0, alpha=c), dim=-1)
        out = torch.addmm(f, f, w_feat)
        out.addmm_(attn, w_token)
        ctx.save_for_backward(f, tokens_t, w_feat, w_token, attn)
        ctx.c = c
        return out

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        f, tokens_t, w_feat, w_token, attn = ctx.saved_tensors
        need_f, need_t, need_wf, need_wt, _ = ctx.needs_input_grad
        grad = grad.contiguous()
        g_f = g_t = g_wf = g_wt = None
        if need_f or need_t:
            g_logits = torch._softmax_backward_data(grad @ w_token.t(), attn, -1, attn.dtype)
            if need_f:
                g_f = torch.addmm(grad, grad, w_feat.t())
                g_f.addmm_(g_logits, tokens_t.t(), alpha=ctx.c)
            if need_t:
                g_t = torch.addmm(tokens_t.new_zeros(()), f.t(), g_logits, beta=0, alpha=ctx.c)
        if need_wf:
            g_wf = f.t() @ grad
        if need_wt:
            g_wt = attn.t() @ grad
        return g_f, g_t, g_wf, g_wt, None


class LoRA(nn.Module):
    """Low-rank update ``(alpha / r) * B A x`` for one frozen Linear; B starts at zero."""

    def __init__(self, in_features: int, out_features: int, rank: int = 4, alpha: float = 4.0) -> None:
        super().__init__()
        if rank < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {rank}")
        self.lora_a = nn.Linear(in_features, rank, bias=False)
        self.lora_b = nn.Linear(rank, out_features, bias=False)
        nn.init.kaiming_uniform_(self.lora_a.weight, a=math.sqrt(5))
        # Zero B: the adapted encoder starts exactly equal to the pretrained one.
        nn.init.zeros_(self.lora_b.weight)
        self.scaling = alpha / rank

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.lora_b(self.lora_a(x)) * self.scaling


def encoder_block_groups(image_encoder: nn.Module, family: str) -> list[list[tuple[str, nn.Module]]]:
    """The encoder's transformer blocks, grouped by width: ``[[(name, block), ...], ...]``.

    EfficientSAM: one group (``blocks.*``). MobileSAM: one group per attention stage
    (``layers.{1,2,3}.blocks.*``); stage 0 is convolutional and gets no adapter.
    """
    if family == "efficient_sam":
        blocks = getattr(image_encoder, "blocks", None)
        if blocks is None:
            raise ValueError("EfficientSAM image encoder has no 'blocks' attribute to adapt")
        return [[(f"blocks.{i}", b) for i, b in enumerate(blocks)]]
    if family == "mobile_sam":
        layers = getattr(image_encoder, "layers", None)
        if layers is None:
            raise ValueError("MobileSAM image encoder has no 'layers' attribute to adapt")
        groups = []
        for k, layer in enumerate(layers):
            blocks = [(f"layers.{k}.blocks.{i}", b) for i, b in enumerate(getattr(layer, "blocks", []))]
            # Only attention blocks carry tokens; MBConv blocks have no 'attn'.
            blocks = [(n, b) for n, b in blocks if hasattr(b, "attn")]
            if blocks:
                groups.append(blocks)
        return groups
    raise ValueError(f"unknown SAM family {family!r}: expected 'mobile_sam' or 'efficient_sam'")


def block_width(block: nn.Module) -> int:
    """Channel width of a transformer block, read from its attention's qkv projection."""
    qkv = getattr(getattr(block, "attn", None), "qkv", None)
    if not isinstance(qkv, nn.Linear):
        raise ValueError(f"cannot find block width: {type(block).__name__} has no attn.qkv Linear")
    return qkv.in_features


class EncoderAdapter(nn.Module):
    """Base class: owns the adapter parameters and the hooks that apply them to a frozen encoder."""

    kind = "none"

    def __init__(self) -> None:
        super().__init__()
        self._handles: list[Any] = []

    def _hook(self, module: nn.Module, fn: Callable[..., Any]) -> None:
        self._handles.append(module.register_forward_hook(fn))

    def detach(self) -> None:
        """Remove the hooks; the encoder computes its pretrained function again."""
        for h in self._handles:
            h.remove()
        self._handles.clear()

    def extra_repr(self) -> str:
        return f"kind={self.kind!r}, hooks={len(self._handles)}"


class ReinAdapter(EncoderAdapter):
    """Rein after every transformer block of the encoder (one :class:`Rein` per width group)."""

    kind = "rein"

    def __init__(
        self,
        image_encoder: nn.Module,
        family: str,
        *,
        num_tokens: int = 100,
        rank: int | None = None,
        patch_size: int = 16,
    ) -> None:
        super().__init__()
        groups = encoder_block_groups(image_encoder, family)
        if not groups:
            raise ValueError(f"{family} image encoder has no transformer blocks for Rein")
        reins = []
        for group in groups:
            widths = {block_width(b) for _, b in group}
            if len(widths) != 1:
                raise ValueError(f"blocks {[n for n, _ in group]} have mixed widths {sorted(widths)}")
            # Width comes from the encoder itself, so ViT-s gets 384-wide tokens (the official code
            # hard-codes 192 and crashes there).
            reins.append(Rein(len(group), widths.pop(), num_tokens, rank, patch_size))
        self.reins = nn.ModuleList(reins)
        self.sites = [[name for name, _ in group] for group in groups]
        for g, group in enumerate(groups):
            for layer, (_, block) in enumerate(group):
                self._hook(block, functools.partial(self._run_rein, g, layer))

    # A bound method inside a partial (not a closure): ``copy.deepcopy`` of the whole model rebinds
    # it to the copied adapter, so a copied model never runs the original's parameters.
    def _run_rein(self, group: int, layer: int, module: nn.Module, inputs: Any, output: Any) -> torch.Tensor:
        if not isinstance(output, torch.Tensor):
            raise TypeError(f"Rein expects a block to return a tensor, got {type(output).__name__}")
        return self.reins[group](output, layer)


class LoRAAdapter(EncoderAdapter):
    """LoRA on every attention ``qkv`` projection of the encoder (the fused q/k/v as a whole)."""

    kind = "lora"

    def __init__(self, image_encoder: nn.Module, *, rank: int = 4, alpha: float = 4.0) -> None:
        super().__init__()
        targets = [
            (name, m)
            for name, m in image_encoder.named_modules()
            if name.endswith("attn.qkv") and isinstance(m, nn.Linear)
        ]
        if not targets:
            raise ValueError("image encoder has no '*.attn.qkv' Linear layers for LoRA")
        self.layers = nn.ModuleList(LoRA(m.in_features, m.out_features, rank, alpha) for _, m in targets)
        self.sites = [name for name, _ in targets]
        for i, (_, module) in enumerate(targets):
            self._hook(module, functools.partial(self._run_lora, i))

    def _run_lora(
        self, index: int, module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor
    ) -> torch.Tensor:
        return output + self.layers[index](inputs[0])


def resolve_rein_rank(variant: str, rank: int, family: str) -> int | None:
    """``None`` (full-rank tokens) or the low rank, following the official choice under ``'auto'``.

    The official code uses full-rank Rein on EfficientSAM and low-rank (r = 16) Rein on TinyViT.
    """
    if variant not in REIN_VARIANTS:
        raise ValueError(f"rein_variant must be one of {REIN_VARIANTS}, got {variant!r}")
    if variant == "auto":
        variant = "low_rank" if family == "mobile_sam" else "full"
    return rank if variant == "low_rank" else None


def build_adapter(
    kind: str,
    image_encoder: nn.Module,
    family: str,
    *,
    rein_variant: str = "auto",
    rein_rank: int = 16,
    rein_tokens: int = 100,
    lora_rank: int = 4,
    lora_alpha: float = 4.0,
) -> EncoderAdapter | None:
    """Attach an adapter of ``kind`` (``'rein' | 'lora' | 'none'``) to ``image_encoder``."""
    if kind == "none":
        return None
    if kind == "rein":
        rank = resolve_rein_rank(rein_variant, rein_rank, family)
        return ReinAdapter(image_encoder, family, num_tokens=rein_tokens, rank=rank)
    if kind == "lora":
        return LoRAAdapter(image_encoder, rank=lora_rank, alpha=lora_alpha)
    raise ValueError(f"adapter must be one of {ADAPTER_KINDS}, got {kind!r}")
