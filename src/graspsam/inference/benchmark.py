"""Timing the inference path: encoder, decoder per prompt, post-processing, end to end; and a server
load test.

What is timed (wall clock, ``time.perf_counter``, median over ``repeats`` after ``warmup`` runs):

* ``encode_ms``: ``set_image`` = preprocessing + image encoder + the prompt-independent half of the
  decoder, once per image.
* ``decode_ms_per_prompt``: the batched decoder call divided by its prompt count (1 and P prompts).
* ``postprocess_ms_per_prompt``: maps -> ranked grasps and the full-resolution mask, per prompt.
* ``end_to_end_ms``: a new image and its prompts, ``set_image`` + ``predict_batch``, for 1 and P
  prompts (each a ``points_per_prompt``-point prompt, as in the official evaluation).
* ``cpu_ms``: process CPU time of encode and end to end (a load-independent cross-check on a shared
  machine; with one thread it approximates the wall time on an idle one).

Only this machine's figures are reported: a ratio to the official code is meaningful only when both
are measured side by side on the same CPU, which ``benchmarks/official_side_by_side.py --official DIR``
does with a checkout of the official code.

bfloat16 is timed only where the CPU has bfloat16 units (:func:`graspsam.modeling.fused_ops.
cpu_bf16_supported`); elsewhere autocast emulates it many times slower than float32, and asking for it
is an error that says so.
"""

from __future__ import annotations

import copy
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from graspsam.inference.predictor import GraspPredictor
from graspsam.modeling.fast_paths import fast_paths
from graspsam.structures.prompts import Prompt

_CPU_MS: list[float] = []  # process CPU time of the last _median call (see benchmark_predictor)


def _median(fn: Callable[[], Any], repeats: int, warmup: int) -> tuple[float, Any]:
    out = None
    for _ in range(warmup):
        out = fn()
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        times.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    _CPU_MS[:] = [statistics.median(cpu)]
    return statistics.median(times), out


def make_prompts(n: int, points: int, h: int, w: int, seed: int = 0) -> list[Prompt]:
    rng = np.random.default_rng(seed)
    return [
        Prompt(
            point_coords=rng.uniform([0.2 * w, 0.2 * h], [0.8 * w, 0.8 * h], size=(points, 2)),
            point_labels=np.ones(points, dtype=np.int64),
        )
        for _ in range(n)
    ]


def benchmark_predictor(
    predictor: GraspPredictor,
    *,
    image_size: int = 1024,
    many: int = 10,
    points_per_prompt: int = 10,
    repeats: int = 3,
    warmup: int = 1,
    seed: int = 0,
) -> dict[str, Any]:
    """Time one predictor (see the module docstring); returns a JSON-ready dict of milliseconds."""
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8)
    one = make_prompts(1, points_per_prompt, image_size, image_size, seed)
    batch = make_prompts(many, points_per_prompt, image_size, image_size, seed + 1)

    encode_ms, _ = _median(lambda: predictor.set_image(image), repeats, warmup)
    encode_cpu = _CPU_MS[0]
    stats: dict[str, list[float]] = {"decode_1": [], "post_1": [], "decode_n": [], "post_n": []}

    def run(prompts: list[Prompt], tag: str) -> list[Any]:
        res = predictor.predict_batch(prompts)
        stats[f"decode_{tag}"].append(res[0].timings["decode"])
        stats[f"post_{tag}"].append(res[0].timings["postprocess"])
        return res

    _median(lambda: run(one, "1"), repeats, warmup)
    predict_1_cpu = _CPU_MS[0]
    _median(lambda: run(batch, "n"), repeats, warmup)
    predict_n_cpu = _CPU_MS[0]
    e2e_1, _ = _median(lambda: (predictor.set_image(image), predictor.predict_batch(one)), repeats, warmup)
    e2e_1_cpu = _CPU_MS[0]
    e2e_n, _ = _median(lambda: (predictor.set_image(image), predictor.predict_batch(batch)), repeats, warmup)
    e2e_n_cpu = _CPU_MS[0]
    med = {k: statistics.median(v[warmup:] or v) for k, v in stats.items()}
    return {
        "encode_ms": encode_ms,
        "decode_ms_per_prompt": {"1": med["decode_1"], str(many): med["decode_n"]},
        "postprocess_ms_per_prompt": {"1": med["post_1"], str(many): med["post_n"]},
        "end_to_end_ms": {"1": e2e_1, str(many): e2e_n},
        # Process CPU time (all threads): on a shared machine wall time includes waiting for a core;
        # with --threads 1 this is close to the single-thread wall time on an idle machine.
        "cpu_ms": {
            "encode": encode_cpu,
            "decode_and_postprocess_1": predict_1_cpu,
            f"decode_and_postprocess_{many}": predict_n_cpu,
            "end_to_end_1": e2e_1_cpu,
            f"end_to_end_{many}": e2e_n_cpu,
        },
    }


def compare_outputs(
    reference: GraspPredictor,
    other: GraspPredictor,
    *,
    image_size: int = 1024,
    points_per_prompt: int = 10,
    seed: int = 0,
    reference_fast_paths: bool = True,
) -> dict[str, float]:
    """How far ``other`` (e.g. bfloat16) is from ``reference`` on one image and prompt.

    ``reference_fast_paths=False`` runs the reference with :mod:`graspsam.modeling.fast_paths` off:
    the plain computation, in the official code's order, that the optimised one must reproduce.
    """

    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8)
    prompt = make_prompts(1, points_per_prompt, image_size, image_size, seed)
    out = []
    for p, fast in ((reference, reference_fast_paths), (other, True)):
        with fast_paths(fast):
            p.set_image(image)
            out.append(p.predict_batch(prompt, top_k=1)[0])
    a, b = out
    union = np.logical_or(a.mask, b.mask).sum()
    diff = {k: float(np.abs(a.maps[k] - b.maps[k]).max()) for k in ("quality", "width")}
    result = {
        "max_abs_diff_quality": diff["quality"],
        "max_abs_diff_width_px": diff["width"],
        "mask_iou": float(np.logical_and(a.mask, b.mask).sum() / union) if union else 1.0,
    }
    if len(a.grasps) and len(b.grasps):
        result["best_grasp_centre_shift_px"] = float(np.linalg.norm(a.grasps.center[0] - b.grasps.center[0]))
    return result


def run_benchmark(
    backbones: list[str],
    *,
    adapter: str = "rein",
    precisions: tuple[str, ...] | None = None,
    threads: int | None = 2,
    image_size: int = 1024,
    many: int = 10,
    points_per_prompt: int = 10,
    repeats: int = 3,
    warmup: int = 1,
    device: str = "cpu",
    log: Callable[[str], None] | None = print,
) -> dict[str, Any]:
    """Benchmark ``graspsam_<backbone>_<adapter>`` (random weights) for each backbone and precision.

    ``precisions=None``: float32, and bfloat16 where the device runs it natively. Asking for bfloat16
    on a CPU that would emulate it is a ``ValueError`` that says so.
    """
    from graspsam.modeling import fused_ops
    from graspsam.modeling.registry import build_graspsam

    emulated = fused_ops.bf16_emulated_reason(device)
    if precisions is None:
        precisions = ("float32",) if emulated else ("float32", "bfloat16")
        if emulated and log:
            log(f"bfloat16 not timed: {emulated}")
    elif "bfloat16" in precisions and emulated:
        raise ValueError(f"cannot time bfloat16: {emulated}; time float32 only (--precision float32)")
    if threads:
        torch.set_num_threads(threads)
    report: dict[str, Any] = {
        "threads": torch.get_num_threads(),
        "device": device,
        "image_size": image_size,
        "points_per_prompt": points_per_prompt,
        "prompts": many,
        "repeats": repeats,
        "torch": torch.__version__,
        "cpu_bf16": fused_ops.cpu_bf16_supported(),
        "results": {},
    }
    for backbone in backbones:
        torch.manual_seed(0)
        # "tiny" is the small test configuration (seconds on a CPU), the rest are the paper's backbones.
        model = build_graspsam(f"graspsam_{backbone}_{adapter}").to(device).eval()
        entry: dict[str, Any] = {}
        preds = {}
        for precision in precisions:
            # int8 converts its model in place: it gets a copy, the other precisions the float model.
            pred = GraspPredictor(copy.deepcopy(model) if precision == "int8" else model, device=device,
                                  precision=precision)
            preds[precision] = pred
            if log:
                log(f"{backbone}+{adapter} {precision}: timing ...")
            entry[precision] = benchmark_predictor(
                pred,
                image_size=image_size,
                many=many,
                points_per_prompt=points_per_prompt,
                repeats=repeats,
                warmup=warmup,
            )
            if log:
                t = entry[precision]
                log(
                    f"  encode {t['encode_ms']:.0f} ms | "
                    f"decode/prompt {t['decode_ms_per_prompt']['1']:.1f} ms "
                    f"(x{many} batch: {t['decode_ms_per_prompt'][str(many)]:.1f}) | post/prompt "
                    f"{t['postprocess_ms_per_prompt']['1']:.1f} ms | end-to-end 1: "
                    f"{t['end_to_end_ms']['1']:.0f} ms, {many}: {t['end_to_end_ms'][str(many)]:.0f} ms"
                )
        if "float32" in preds:
            # The optimised float32 path against the plain one (no fused kernels, no channels-last).
            entry["float32_vs_plain"] = compare_outputs(
                GraspPredictor(copy.deepcopy(model).to(memory_format=torch.contiguous_format),
                               device=device, channels_last=False),
                preds["float32"],
                image_size=image_size,
                points_per_prompt=points_per_prompt,
                reference_fast_paths=False,
            )
            if log:
                d = entry["float32_vs_plain"]
                log(f"  float32 vs plain path: max |d quality| {d['max_abs_diff_quality']:.1e}, "
                    f"max |d width| {d['max_abs_diff_width_px']:.1e} px, mask IoU {d['mask_iou']:.4f}")
        for other in ("bfloat16", "int8"):
            if "float32" in preds and other in preds:
                entry[f"{other}_vs_float32"] = compare_outputs(
                    preds["float32"], preds[other], image_size=image_size, points_per_prompt=points_per_prompt
                )
        report["results"][f"{backbone}_{adapter}"] = entry
    return report


def server_load_test(
    url: str,
    image: bytes,
    *,
    clients: int = 8,
    requests_per_client: int = 5,
    prompts: str = '[{"point_coords": [[40, 40]], "point_labels": [1]}]',
    timeout_s: float = 60.0,
    upload_every: int = 2,
) -> dict[str, Any]:
    """``clients`` threads each send ``requests_per_client`` ``/api/predict`` requests to ``url``.

    Every ``upload_every``-th request uploads the image (full path, cache hit after the first);
    the others use the ``image_id``. Bounded: each request has ``timeout_s``. Returns counts,
    requests/s and latency percentiles (ms).
    """
    import concurrent.futures as cf

    import httpx

    with httpx.Client(timeout=timeout_s) as c:
        up = c.post(f"{url}/api/images", files={"image": ("img.png", image, "image/png")})
        up.raise_for_status()
        image_id = up.json()["image_id"]

    def client_run(k: int) -> list[tuple[int, float, str]]:
        out = []
        with httpx.Client(timeout=timeout_s) as c:
            for i in range(requests_per_client):
                t0 = time.perf_counter()
                try:
                    if (k + i) % upload_every == 0:
                        r = c.post(
                            f"{url}/api/predict",
                            data={"prompts": prompts},
                            files={"image": ("img.png", image, "image/png")},
                        )
                    else:
                        r = c.post(f"{url}/api/predict", data={"prompts": prompts, "image_id": image_id})
                    out.append(
                        (r.status_code, (time.perf_counter() - t0) * 1e3, "" if r.is_success else r.text)
                    )
                except httpx.HTTPError as exc:
                    out.append((0, (time.perf_counter() - t0) * 1e3, repr(exc)))
        return out

    t0 = time.perf_counter()
    with cf.ThreadPoolExecutor(clients) as pool:
        rows = [row for chunk in pool.map(client_run, range(clients)) for row in chunk]
    wall = time.perf_counter() - t0
    lat = np.array([r[1] for r in rows])
    ok = sum(1 for r in rows if r[0] == 200)
    return {
        "clients": clients,
        "requests": len(rows),
        "ok": ok,
        "errors": [r for r in rows if r[0] != 200][:5],
        "wall_s": wall,
        "requests_per_s": len(rows) / wall,
        "latency_ms": {f"p{q}": float(np.percentile(lat, q)) for q in (50, 90, 99)}
        | {"max": float(lat.max())},
    }
