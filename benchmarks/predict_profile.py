"""Where one end-to-end predict spends its time, outside and inside the image encoder.

    python benchmarks/predict_profile.py [--threads 1] [--prompts 1,10] [--repeats 5] [--postprocess paper]

The model is ``graspsam_mobile_sam_rein`` (or ``--model``) with seeded random weights, every trainable
tensor and the BatchNorm statistics drawn as ``benchmarks/official_side_by_side.py`` draws them (so the
quality maps have peaks above the threshold and the post-processing does its full work). The image
is 1024 x 1024 random RGB and each prompt 10 foreground points, as in that benchmark. Each stage is
timed by wrapping the function or module that does it (nested stages are counted in their parent
too); the table gives the median milliseconds over ``--repeats`` calls after one warm-up.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from graspsam.inference import postprocess as post_mod
from graspsam.inference import predictor as pred_mod
from graspsam.modeling import grasp_decoder
from graspsam.modeling import sam as sam_mod
from graspsam.modeling.registry import build_graspsam
from graspsam.structures import grasp_maps, map_filters

sys.path.insert(0, str(Path(__file__).resolve().parent))
from official_side_by_side import _inputs, _prompts, _random_like

_TIMES: dict[str, list[float]] = defaultdict(list)
_CPU: dict[str, list[float]] = defaultdict(list)  # process CPU ms (all threads): less hit by a busy machine


def randomised_model(name: str) -> torch.nn.Module:
    """``name`` with random weights, trainable tensors and BatchNorm statistics randomised as the
    side-by-side benchmark does."""
    model = build_graspsam(name, seed=0).eval()
    gen = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for n, t in sorted(model.state_dict().items()):
            trainable = n.startswith(("adapter.", "decoder."))
            if trainable or n.endswith(("running_var", "running_mean")):
                if t.is_floating_point():
                    t.copy_(_random_like(n, t, gen))
    return model


def _timed(label: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            _TIMES[label].append((time.perf_counter() - t0) * 1e3)
            _CPU[label].append((time.process_time() - c0) * 1e3)

    return wrapper


def _wrap_module(label: str, module: torch.nn.Module) -> None:
    module.forward = _timed(label, module.forward)  # type: ignore[method-assign]


class _Functional:
    """``torch.nn.functional`` for the post-processing module alone, with a timed ``interpolate``."""

    def __init__(self, interpolate: Callable[..., Any]) -> None:
        self.interpolate = interpolate

    def __getattr__(self, name: str) -> Any:
        return getattr(torch.nn.functional, name)


def instrument(model: torch.nn.Module) -> None:
    """Wrap the stages of set_image / predict_batch with timers (module-level functions and modules)."""
    pred_mod.as_rgb_uint8 = _timed("set_image: image check", pred_mod.as_rgb_uint8)
    sam_mod.preprocess_image = _timed("set_image: preprocess (resize, normalise, pad)",
                                      sam_mod.preprocess_image)
    model.encode_backbone = _timed("set_image: image encoder + adapter", model.encode_backbone)
    model.decoder.image_features = _timed("set_image: G.S. image half (4 upscalers)",
                                          model.decoder.image_features)
    pe = model.sam.prompt_encoder
    pe.embed_labelled_points = _timed("decode: prompt encoder", pe.embed_labelled_points)
    pe.get_dense_pe = _timed("decode: dense PE", pe.get_dense_pe)
    md = model.sam.mask_decoder
    _wrap_module("decode: two-way transformer", md.transformer)
    _wrap_module("decode: SAM output upscaling (2 ConvT)", md.output_upscaling)
    _wrap_module("decode: token MLPs (hf + 4 grasp)", model.decoder.hf_mlp)
    for m in model.decoder.grasp_mlp:
        _wrap_module("decode: token MLPs (hf + 4 grasp)", m)
    grasp_decoder.project_refined = _timed("decode: G.S. refine convs (folded)",
                                           grasp_decoder.project_refined)
    _wrap_module("decode: G.S. refine convs (plain)", model.decoder.embedding_maskfeature)
    _wrap_module("decode: G.S. refine convs (plain)", model.decoder.embedding_graspfeature)
    _wrap_module("decode: grasp header", model.decoder.grasp_header)
    _wrap_module("decode: GraspDecoder.forward (all of the above but the prompt encoder)", model.decoder)
    model.decode = _timed("decode: total", model.decode)
    post_mod.maps_to_results = _timed("post: total", post_mod.maps_to_results)
    pred_mod.maps_to_results = post_mod.maps_to_results
    post_mod.decode_grasp_maps = _timed("post: decode_grasp_maps (smoothing, peaks)",
                                        grasp_maps.decode_grasp_maps)
    grasp_maps.hot_region = _timed("post:   hot_region (quality blur)", map_filters.hot_region)
    grasp_maps.peaks_of_one_map = _timed("post:   peaks", map_filters.peaks_of_one_map)
    grasp_maps.smoothed_at = _timed("post:   smoothed_at (angle, width)", map_filters.smoothed_at)
    post_mod.F = _Functional(_timed("post: mask upsample (interpolate)", torch.nn.functional.interpolate))
    post_mod.GraspResult = _timed("post: GraspResult objects", post_mod.GraspResult)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="graspsam_mobile_sam_rein")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--prompts", default="1,10")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--postprocess", default="paper",
                    help="'paper' (as the side-by-side benchmark) or 'default'")
    ap.add_argument("--torch-profile", type=int, default=0, metavar="N",
                    help="also print torch.profiler's N most expensive operators of one call")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = randomised_model(args.model)
    pred = pred_mod.GraspPredictor(model, postprocess=args.postprocess)
    instrument(model)
    image, points = _inputs()
    for n in (int(v) for v in args.prompts.split(",")):
        prompts = ([{"point_coords": points, "point_labels": np.ones(len(points))}] if n == 1 else
                   [{"point_coords": p, "point_labels": np.ones(len(p))} for p in _prompts(n, 0)])

        def call(prompts: list[dict[str, Any]] = prompts) -> None:
            pred.set_image(image)
            pred.predict_batch(prompts)

        call()
        totals, cpu_totals = [], []
        per_run: list[dict[str, tuple[float, float]]] = []
        for _ in range(args.repeats):
            _TIMES.clear()
            _CPU.clear()
            t0, c0 = time.perf_counter(), time.process_time()
            call()
            totals.append((time.perf_counter() - t0) * 1e3)
            cpu_totals.append((time.process_time() - c0) * 1e3)
            per_run.append({k: (sum(v), sum(_CPU[k])) for k, v in _TIMES.items()})
        total, cpu_total = statistics.median(totals), statistics.median(cpu_totals)
        print(f"\n{args.model}, {n} prompt(s), {args.threads} thread(s), postprocess={args.postprocess}: "
              f"end to end {total:.1f} ms wall, {cpu_total:.1f} ms CPU (medians of {args.repeats})")
        print("| stage | wall ms | CPU ms | % of end-to-end CPU |\n|---|---|---|---|")
        wall = {k: statistics.median(r[k][0] for r in per_run) for k in per_run[0]}
        cpu = {k: statistics.median(r[k][1] for r in per_run) for k in per_run[0]}
        for k in sorted(wall, key=lambda k: (k.split(":")[0] != "set_image", k.split(":")[0], -cpu[k])):
            print(f"| {k} | {wall[k]:.1f} | {cpu[k]:.1f} | {100 * cpu[k] / cpu_total:.1f} |")
        if args.torch_profile:
            from torch.profiler import ProfilerActivity, profile

            pred.set_image(image)
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                pred.predict_batch(prompts)
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.torch_profile))


if __name__ == "__main__":
    main()
