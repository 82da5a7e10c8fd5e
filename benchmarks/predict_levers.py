"""End-to-end predict speed and output deviation of inference variants, one process per measurement.

    python benchmarks/predict_levers.py eager plain int8-decoder onnx [--threads 1,2] [--pairs 3]
    python benchmarks/predict_levers.py eager eager@/path/to/other/src ...   # A/B against another tree

Each variant runs in its own process, the variants in turn (A B C A B C ...), ``--pairs`` rounds per
thread count. A process builds ``graspsam_mobile_sam_rein`` (or ``--model``) with the seeded random
weights of ``benchmarks/predict_profile.py`` (those of ``benchmarks/official_side_by_side.py``), then
times, like that benchmark, ``set_image`` + ``predict_batch`` with 1 prompt and with 10 prompts on one
1024 px image (10 points each, ``postprocess="paper"``), the median of ``--repeats`` after one
warm-up, wall and process CPU seconds. It also gives the largest ``|d| / (1 + |ref|)`` of the five
output maps of one prompt against the plain eager float32 computation (fast paths off) in the same
process, and how far the top-1 grasp moved.

Variants: ``eager`` (the default predictor), ``plain`` (fast paths off), ``int8``
(``GraspPredictor(precision="int8")``: the image encoder's ``nn.Linear`` layers dynamically
quantised), ``int8-decoder`` / ``int8-all`` (``torch.ao.quantization.quantize_dynamic`` of the
``nn.Linear`` layers of both decoders, alone or with the encoder's; experiments, not product
options), ``onnx`` (``graspsam.export`` run by onnxruntime with
``--threads`` intra-op threads; exported once into ``--export-dir``). ``NAME@DIR`` runs variant NAME
with ``DIR`` first on ``PYTHONPATH`` (e.g. the ``src`` of another checkout).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
FIELDS = ("mask", "quality", "angle_cos", "angle_sin", "width")
VARIANTS = ("eager", "plain", "int8", "int8-decoder", "int8-all", "onnx")


def _quantize_decoders(model: Any) -> None:
    import torch
    from torch.ao.quantization import quantize_dynamic

    for part in (model.sam.mask_decoder, model.decoder):
        names = {n for n, m in part.named_modules() if type(m) is torch.nn.Linear}
        quantize_dynamic(part, names, dtype=torch.qint8, inplace=True)


def child(args: dict[str, Any]) -> dict[str, Any]:
    import torch

    torch.set_num_threads(args["threads"])
    sys.path.insert(0, str(HERE))
    from official_side_by_side import _inputs, _prompts
    from predict_profile import randomised_model

    from graspsam.inference.predictor import GraspPredictor
    from graspsam.modeling.fast_paths import fast_paths

    variant = args["variant"]
    model = randomised_model(args["model"])
    image, points = _inputs()
    x, _ = model.preprocess(image)
    coords = torch.as_tensor(points, dtype=torch.float32)[None, None]
    labels = torch.ones(1, 1, len(points), dtype=torch.long)
    reference_model = copy.deepcopy(model)
    with torch.inference_mode(), fast_paths(False):
        ref = reference_model(x, coords, labels)
    ref_top = GraspPredictor(reference_model, postprocess="paper")
    with fast_paths(False):
        ref_top.set_image(image)
        ref_grasp = ref_top.predict(point_coords=points, point_labels=np.ones(len(points))).grasps
    del ref_top, reference_model

    if variant in ("int8-decoder", "int8-all"):
        _quantize_decoders(model)
    if variant == "onnx":
        from graspsam.export import OnnxGraspModel

        model = OnnxGraspModel(args["export_dir"], threads=args["threads"])
    precision = "int8" if variant in ("int8", "int8-all") else "float32"
    pred = GraspPredictor(model, postprocess="paper", precision=precision)
    with torch.inference_mode(), fast_paths(variant != "plain"):
        feats = model.encode_image(x.contiguous(memory_format=torch.channels_last)
                                   if variant != "onnx" else x)
        out = model.decode(feats, coords, labels)
    dev = {k: float(((getattr(out, k).float() - getattr(ref, k)).abs() / (1 + getattr(ref, k).abs())).max())
           for k in FIELDS}

    one = [{"point_coords": points, "point_labels": np.ones(len(points))}]
    many = [{"point_coords": p, "point_labels": np.ones(len(p))} for p in _prompts(10, 0)]

    def timed(prompts: list[dict[str, Any]]) -> tuple[float, float, Any]:
        with fast_paths(variant != "plain"):
            pred.set_image(image)
            pred.predict_batch(prompts)  # warm-up
            wall, cpu = [], []
            for _ in range(args["repeats"]):
                t0, c0 = time.perf_counter(), time.process_time()
                pred.set_image(image)
                res = pred.predict_batch(prompts)
                wall.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
        return statistics.median(wall), statistics.median(cpu), res

    e2e1, cpu1, res1 = timed(one)
    e2e10, cpu10, _ = timed(many)
    top: dict[str, float] | None = None
    g = res1[0].grasps
    if len(g) and len(ref_grasp):
        da = (float(g.angle[0]) - float(ref_grasp.angle[0]) + np.pi / 2) % np.pi - np.pi / 2
        top = {"centre_px": float(np.hypot(*(g.center[0] - ref_grasp.center[0]))),
               "angle_deg": float(abs(np.degrees(da))),
               "opening_px": float(abs(g.width[0] - ref_grasp.width[0]))}
    return {"e2e_1_s": e2e1, "e2e_10_s": e2e10, "cpu_e2e_1_s": cpu1, "cpu_e2e_10_s": cpu10,
            "max_rel_diff": dev, "top1_vs_plain": top}


def _run(spec: str, threads: int, a: argparse.Namespace) -> dict[str, Any]:
    variant, _, src = spec.partition("@")
    env = dict(os.environ)
    src_path = src or str(HERE.parent / "src")
    env["PYTHONPATH"] = src_path + os.pathsep + env.get("PYTHONPATH", "")
    payload = {"variant": variant, "threads": threads, "model": a.model, "repeats": a.repeats,
               "export_dir": a.export_dir}
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--_child", json.dumps(payload)],
                          env=env, capture_output=True, text=True)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not line:
        raise SystemExit(f"{spec} ({threads} threads) failed:\n" + "\n".join(proc.stderr.splitlines()[-15:]))
    return json.loads(line[-1][7:])


def _export(a: argparse.Namespace) -> None:
    if (Path(a.export_dir) / "manifest.json").is_file():
        return
    sys.path.insert(0, str(HERE))
    from predict_profile import randomised_model

    from graspsam.export import export_onnx

    export_onnx(randomised_model(a.model), a.export_dir)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("variants", nargs="*", default=["eager", "plain"])
    ap.add_argument("--model", default="graspsam_mobile_sam_rein")
    ap.add_argument("--threads", default="2", help="comma-separated thread counts")
    ap.add_argument("--pairs", type=int, default=3, help="rounds of all variants per thread count")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--export-dir", default="runs/predict_levers_onnx")
    ap.add_argument("--json", default=None)
    ap.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a._child:
        print("RESULT " + json.dumps(child(json.loads(a._child))))
        return 0
    for spec in a.variants:
        if spec.partition("@")[0] not in VARIANTS:
            ap.error(f"unknown variant {spec!r}; choose from {', '.join(VARIANTS)} (optionally NAME@SRC_DIR)")
    if any(s.startswith("onnx") for s in a.variants):
        _export(a)
    report: dict[str, Any] = {}
    for threads in (int(t) for t in a.threads.split(",")):
        runs: dict[str, list[dict[str, Any]]] = {s: [] for s in a.variants}
        for i in range(a.pairs):
            order = a.variants if i % 2 == 0 else a.variants[::-1]
            for spec in order:
                r = _run(spec, threads, a)
                runs[spec].append(r)
                print(f"{threads} thr, round {i + 1}: {spec}: 1 prompt {r['e2e_1_s']:.3f} s "
                      f"(CPU {r['cpu_e2e_1_s']:.3f}), 10 prompts {r['e2e_10_s']:.3f} s "
                      f"(CPU {r['cpu_e2e_10_s']:.3f})", flush=True)
        print(f"\n| {threads} thread(s) | 1 prompt s | CPU s | 10 prompts s | CPU s | max |d|/(1+|ref|) "
              "| top-1 vs plain (px, deg, px) |\n|---|---|---|---|---|---|---|")
        for spec, rs in runs.items():
            med = {k: statistics.median(r[k] for r in rs) for k in ("e2e_1_s", "cpu_e2e_1_s", "e2e_10_s",
                                                                    "cpu_e2e_10_s")}
            dev = max(rs[0]["max_rel_diff"].values())
            t = rs[0]["top1_vs_plain"]
            top = ("no grasp" if t is None
                   else f"{t['centre_px']:.2g}, {t['angle_deg']:.2g}, {t['opening_px']:.2g}")
            print(f"| {spec} | {med['e2e_1_s']:.3f} | {med['cpu_e2e_1_s']:.3f} | {med['e2e_10_s']:.3f} | "
                  f"{med['cpu_e2e_10_s']:.3f} | {dev:.1e} | {top} |")
            report.setdefault(str(threads), {})[spec] = {"median": med, "runs": rs}
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
