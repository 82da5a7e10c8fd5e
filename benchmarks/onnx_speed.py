"""PyTorch against onnxruntime for one model: encode, decode and end to end through ``GraspPredictor``.

    python benchmarks/onnx_speed.py                                   # the bundled graspsam_default
    python benchmarks/onnx_speed.py --model graspsam_mobile_sam_rein  # 1024 px, random weights

Exports the model (``graspsam.export.export_onnx``, into a temporary folder unless ``--export-dir``),
then runs both predictors on the bundled example scene with the same thread count: median wall ms
of ``set_image`` and of ``predict`` with 1 and with 10 prompts (10-point prompts, the paper's
evaluation prompt), after one warm-up, and the largest difference between the two runtimes' quality
maps. Prints a table; ``--json OUT`` also writes the figures.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from importlib.resources import files
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from graspsam.export import OnnxGraspModel, export_onnx
from graspsam.inference.loading import load_model
from graspsam.inference.predictor import GraspPredictor


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--model", default="graspsam_default")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0, help="the prompts' points")
    parser.add_argument("--export-dir", default=None,
                        help="keep the export here (default: a temporary folder)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    rgb = np.asarray(Image.open(files("graspsam") / "assets/example_scene.png").convert("RGB"))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.export_dir or tmp)
        t0 = time.perf_counter()
        manifest = export_onnx(model, folder, source=args.model)
        export_s = time.perf_counter() - t0
        predictors = {
            "pytorch": GraspPredictor(model),
            "onnxruntime": GraspPredictor(OnnxGraspModel(folder, threads=args.threads)),
        }
        rng = np.random.default_rng(args.seed)
        h, w = rgb.shape[:2]
        prompts = [
            {"point_coords": rng.uniform([0, 0], [w, h], size=(10, 2)), "point_labels": np.ones(10, int)}
            for _ in range(10)
        ]
        rows, quality = {}, {}
        for name, predictor in predictors.items():
            predictor.set_image(rgb)
            rows[name] = {
                "encode_ms": _median_ms(lambda p=predictor: p.set_image(rgb), args.repeats),
                "predict_1_ms": _median_ms(lambda p=predictor: p.predict(**prompts[0]), args.repeats),
                "predict_10_ms": _median_ms(lambda p=predictor: p.predict_batch(prompts), args.repeats),
            }
            quality[name] = [r.maps["quality"] for r in predictor.predict_batch(prompts)]
    diff = max(float(np.abs(a - b).max()) for a, b in zip(quality["pytorch"], quality["onnxruntime"]))
    print(f"{args.model}: {model.img_size} px, {args.threads} threads, median of {args.repeats}; "
          f"export {export_s:.1f} s, opset {manifest['opset']}")
    print("| runtime | set_image ms | predict, 1 prompt ms | predict_batch, 10 prompts ms |")
    print("|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['encode_ms']:.1f} | {r['predict_1_ms']:.1f} | {r['predict_10_ms']:.1f} |")
    print(f"largest |quality difference| over the 10 prompts: {diff:.2e}")
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"model": args.model, "threads": args.threads, "repeats": args.repeats, "export_s": export_s,
             "rows": rows, "max_quality_diff": diff, "verified": manifest["verified"]}, indent=2) + "\n")


if __name__ == "__main__":
    main()
