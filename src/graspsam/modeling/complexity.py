"""Parameter and FLOP counts of GraspSAM models, beside the paper's backbone table.

Convention (how to read our figures):

* **FLOPs** are what ``torch.utils.flop_counter.FlopCounterMode`` counts: 2 per multiply-accumulate
  of every matmul / batched matmul / linear / convolution / transposed convolution / SDPA op;
  element-wise ops (norms, activations, softmax, additions) count 0.
* **MACs = FLOPs / 2**. The paper's "FLOPs (G)" column is MACs (the notes reproduce it with
  ``ptflops`` ``backend='aten'``, which counts MACs), so compare the paper with our ``macs``.
* Input: one ``1 x 3 x S x S`` image (S = 1024 for the real backbones) and one prompt of 10
  foreground points, the paper's training/evaluation prompt.
* Parameters are counted once each (deduplicated by identity); ``trainable`` = ``requires_grad``.

Counting runs on the ``meta`` device (shapes only, no arithmetic), so even ViT-s at 1024 takes
about a second on a CPU.

Why our parameter counts differ from the paper's table (15.26 / 15.39 / 32.39 M total,
1.12 / 1.15 / 1.78 M trainable):

* The official model registers SAM's mask decoder under two parents and the counting tool counts it
  twice (+4.06 M); we count it once.
* The official Rein parameters are frozen when the model is built and only become trainable in
  ``model.train()``; the paper counted before that, so its "trainable" is the decoder additions
  alone. Ours includes the adapter, which does train.
* We leave out parameters that never receive a gradient: Rein's query-linking layers
  (``transform``/``merge``, 246 k-747 k) and the grasp header's unused ``fusion`` conv (2).
"""

from __future__ import annotations

import copy
import functools
import json
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from graspsam.modeling.graspsam import GraspSAM
from graspsam.modeling.registry import build_graspsam, get_graspsam_config, list_graspsam_models

from .fast_paths import fast_paths

__all__ = [
    "PAPER_COMPLEXITY",
    "ModelComplexity",
    "count_flops",
    "count_parameters",
    "format_complexity_table",
    "model_complexity",
]

# The paper's "Params (M) / Trainable Params (M) / FLOPs (G)" table (backbone comparison, with
# Rein). Reference figures printed beside ours; never reported as ours.
PAPER_COMPLEXITY: dict[str, dict[str, float]] = {
    "mobile_sam": {"params_total": 15.26e6, "params_trainable": 1.12e6, "macs": 52.03e9},
    "efficient_sam_vitt": {"params_total": 15.39e6, "params_trainable": 1.15e6, "macs": 114.96e9},
    "efficient_sam_vits": {"params_total": 32.39e6, "params_trainable": 1.78e6, "macs": 268.80e9},
}


def _unique_params(module: nn.Module) -> list[nn.Parameter]:
    seen: dict[int, nn.Parameter] = {}
    for p in module.parameters():
        seen.setdefault(id(p), p)
    return list(seen.values())


def count_parameters(model: GraspSAM) -> dict[str, Any]:
    """``{'total', 'trainable', 'parts': {part: n}}``; parts are SAM's three modules, adapter, decoder."""
    parts: dict[str, nn.Module | None] = {
        "sam.image_encoder": model.sam.image_encoder,
        "sam.prompt_encoder": model.sam.prompt_encoder,
        "sam.mask_decoder": model.sam.mask_decoder,
        "adapter": model.adapter,
        "decoder": model.decoder,
    }
    params = _unique_params(model)
    return {
        "total": sum(p.numel() for p in params),
        "trainable": sum(p.numel() for p in params if p.requires_grad),
        "parts": {k: 0 if m is None else sum(p.numel() for p in _unique_params(m)) for k, m in parts.items()},
    }


def benchmark_prompt(img_size: int, num_points: int = 10) -> tuple[torch.Tensor, torch.Tensor]:
    """A fixed ``[1, 1, N, 2]`` set of foreground points on a diagonal of the image, labels ``[1, 1, N]``."""
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    t = torch.linspace(0.25, 0.75, num_points)
    coords = torch.stack([t, t.flip(0)], dim=-1) * img_size
    return coords.view(1, 1, num_points, 2), torch.ones(1, 1, num_points, dtype=torch.long)


def count_flops(model: GraspSAM, num_points: int = 10) -> dict[str, int]:
    """FlopCounterMode FLOPs for one image and one ``num_points`` prompt: ``{'encode', 'decode', 'total'}``.

    ``encode`` = image encoder + adapter + prompt-independent decoder features; ``decode`` = prompt
    encoder + two-way transformer + heads. Runs on a ``meta`` copy (shapes only), so it is fast and
    leaves ``model`` untouched; a model already on ``meta`` is used as is.
    """
    s = model.img_size
    meta = model if next(model.parameters()).is_meta else copy.deepcopy(model).to("meta")
    flags = [(p, p.requires_grad) for p in meta.parameters()]
    was_training = meta.training
    # FlopCounterMode's module tracker fails under no_grad on inputs that require grad.
    meta.eval().requires_grad_(False)
    coords, labels = benchmark_prompt(s, num_points)
    try:
        # Count the model's arithmetic on the plain reference code: the fast paths compute the same
        # function, but their kernels (fused attention, Rein's zero sink row) would be counted
        # differently, and the convention must not depend on an implementation switch.
        with torch.no_grad(), fast_paths(False):
            with FlopCounterMode(display=False) as counter:
                feats = meta.encode_image(torch.zeros(1, 3, s, s, device="meta"))
            encode = counter.get_total_flops()
            with FlopCounterMode(display=False) as counter:
                meta.decode(feats, coords, labels)  # validated on CPU, then moved to meta
            decode = counter.get_total_flops()
    finally:
        meta.train(was_training)
        for p, flag in flags:
            p.requires_grad_(flag)
    return {"encode": int(encode), "decode": int(decode), "total": int(encode + decode)}


@dataclass
class ModelComplexity:
    """One row of the complexity table. ``paper`` holds the paper's figures for the backbone (Rein)."""

    name: str
    backbone: str
    adapter: str
    img_size: int
    num_points: int
    params_total: int
    params_trainable: int
    params_parts: dict[str, int]
    flops: int
    macs: int
    flops_encode: int
    flops_decode: int
    paper: dict[str, float] | None = field(default=None)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def paper_style_params_total(self) -> int:
        """Our total counted the official way: mask decoder twice, adapter excluded."""
        p = self.params_parts
        return self.params_total - p["adapter"] + p["sam.mask_decoder"]

    @property
    def decoder_trainable(self) -> int:
        """Trainable parameters excluding the adapter (what the paper's "trainable" column counts)."""
        return self.params_parts["decoder"]


def model_complexity(name: str, num_points: int = 10, **overrides: Any) -> ModelComplexity:
    """Build ``name`` (on the meta device) and count its parameters and FLOPs.

    Results for registered configurations without overrides are cached per process (keyed on the
    configuration's contents), so repeated ``graspsam info`` reports cost nothing.
    """
    if overrides:
        return _model_complexity(name, num_points, **overrides)
    key = json.dumps(get_graspsam_config(name).to_dict(), sort_keys=True)
    return copy.deepcopy(_cached_complexity(name, key, num_points))


@functools.lru_cache(maxsize=64)
def _cached_complexity(name: str, config_key: str, num_points: int) -> ModelComplexity:
    return _model_complexity(name, num_points)


def _model_complexity(name: str, num_points: int, **overrides: Any) -> ModelComplexity:
    with torch.device("meta"):  # counts depend on shapes only: skip allocating and initialising
        model = build_graspsam(name, **overrides)
    params = count_parameters(model)
    flops = count_flops(model, num_points)
    cfg = model.config
    paper = PAPER_COMPLEXITY.get(cfg.backbone) if cfg.adapter == "rein" else None
    return ModelComplexity(
        name=name,
        backbone=cfg.backbone,
        adapter=cfg.adapter,
        img_size=model.img_size,
        num_points=num_points,
        params_total=params["total"],
        params_trainable=params["trainable"],
        params_parts=params["parts"],
        flops=flops["total"],
        macs=flops["total"] // 2,
        flops_encode=flops["encode"],
        flops_decode=flops["decode"],
        paper=dict(paper) if paper else None,
    )


def all_model_complexities(include_tiny: bool = False, num_points: int = 10) -> list[ModelComplexity]:
    return [model_complexity(n, num_points) for n in list_graspsam_models(include_tiny=include_tiny)]


def format_complexity_table(rows: list[ModelComplexity]) -> str:
    """Plain-text table: ours beside the paper's (M params, G MACs)."""
    head = (
        f"{'model':<36} {'params M':>9} {'(paper)':>8} {'trainable M':>11} {'(paper)':>8} "
        f"{'GMACs':>8} {'(paper)':>8} {'diff':>7} {'GFLOPs':>8}"
    )
    lines = [head, "-" * len(head)]

    def ref(p: dict[str, float], key: str, scale: float) -> str:
        return f"{p[key] / scale:8.2f}" if key in p else f"{'-':>8}"

    for r in rows:
        p = r.paper or {}

        diff = f"{100 * (r.macs / p['macs'] - 1):+6.2f}%" if "macs" in p else f"{'':>7}"
        lines.append(
            f"{r.name:<36} {r.params_total / 1e6:9.2f} {ref(p, 'params_total', 1e6)} "
            f"{r.params_trainable / 1e6:11.3f} {ref(p, 'params_trainable', 1e6)} "
            f"{r.macs / 1e9:8.2f} {ref(p, 'macs', 1e9)} {diff} {r.flops / 1e9:8.2f}"
        )
    lines.append(
        "MACs = FlopCounterMode FLOPs / 2 (matmul/conv only), 1x3xSxS image + one 10-point prompt. "
        "Paper params count SAM's mask decoder twice and exclude the adapter from 'trainable'."
    )
    return "\n".join(lines)


def models_summary(include_tiny: bool = True) -> list[dict[str, Any]]:
    """One short row per registered configuration (the ``models`` list of ``graspsam info --json``)."""
    keys = ("name", "backbone", "adapter", "img_size", "params_total", "params_trainable", "macs", "flops")
    return [{k: getattr(c, k) for k in keys} for c in all_model_complexities(include_tiny=include_tiny)]


def model_report(name: str) -> dict[str, Any]:
    """Everything about one configuration: its counts, the paper's figures, the paper-style recount."""
    c = model_complexity(name)
    report = c.to_dict()
    report["config"] = get_graspsam_config(name).to_dict()
    report["paper_style"] = {
        "params_total": c.paper_style_params_total,
        "params_trainable": c.decoder_trainable,
        "note": "mask decoder counted twice and the adapter left out, as the paper's table does",
    }
    if c.paper:
        report["macs_vs_paper_percent"] = 100.0 * (c.macs / c.paper["macs"] - 1.0)
    return report


def format_model_report(r: dict[str, Any]) -> str:
    """Text for ``graspsam info --model NAME``."""
    paper = r.get("paper") or {}
    style = r["paper_style"]

    def col(ours: float, theirs: float | None, scale: float, unit: str) -> str:
        ref = f"   paper {theirs / scale:8.2f} {unit}" if theirs is not None else ""
        return f"{ours / scale:10.3f} {unit}{ref}"

    lines = [
        f"{r['name']}: backbone {r['backbone']}, adapter {r['adapter']}, input {r['img_size']} px, "
        f"one {r['num_points']}-point prompt",
        f"  params total      {col(r['params_total'], paper.get('params_total'), 1e6, 'M')}",
        f"  params trainable  {col(r['params_trainable'], paper.get('params_trainable'), 1e6, 'M')}",
        f"  MACs              {col(r['macs'], paper.get('macs'), 1e9, 'G')}"
        + (f"   ({r['macs_vs_paper_percent']:+.2f} %)" if "macs_vs_paper_percent" in r else ""),
        f"  FLOPs             {r['flops'] / 1e9:10.3f} G   (FlopCounterMode: 2 per multiply-accumulate)",
        f"  encoder / decoder {r['flops_encode'] / 2e9:10.3f} / {r['flops_decode'] / 2e9:.3f} GMACs",
        "  parameters by part: " + ", ".join(f"{k} {v:,}" for k, v in r["params_parts"].items()),
        f"  counted the paper's way (mask decoder twice, adapter excluded): total "
        f"{style['params_total'] / 1e6:.2f} M, trainable {style['params_trainable'] / 1e6:.2f} M",
        "  The paper's 'FLOPs' are MACs. Its trainable column was counted before the official code "
        "unfreezes the adapter.",
    ]
    return "\n".join(lines)
