"""CPU speed of the GraspSAM model code, fast paths off (reference code) vs on.

Per backbone (with the Rein adapter, random weights: speed does not depend on the values), at
``--image-size`` (default 1024), float32 unless ``--bf16``:

* ``encode``: ``GraspSAM.encode_image`` (SAM image encoder + Rein + prompt-independent decoder half),
* ``decode``: ``GraspSAM.decode`` for one 10-point prompt,
* ``e2e``: both (no post-processing: that belongs to the predictor, ``graspsam benchmark``),
* ``train``: forward + the paper's loss + backward + AdamW step, batch 1.

Inference runs under ``torch.inference_mode``. Each (backbone, task, fast on/off) runs in its own
process, so ``peak GB`` (ru_maxrss) is its own. The primary figure is **CPU seconds of the process**
(``time.process_time``), which a busy shared machine distorts far less than wall time; with
``--threads 1`` it is the single-core cost. Wall seconds are printed beside it. Both are the best of
``--reps`` repetitions after one warm-up.

    python benchmarks/model_speed.py --threads 1 --reps 2
    python benchmarks/model_speed.py --backbones mobile_sam --tasks infer --image-size 512
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time


def _timed(fn, reps: int) -> tuple[float, float]:
    """Best of ``reps`` (CPU s, wall s): other processes only ever add time, so the minimum is the
    least disturbed figure."""
    fn()  # warm-up: allocator, oneDNN primitive caches, the folded Conv-BN weights
    cpu, wall = [], []
    for _ in range(reps):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - t0)
    return min(cpu), min(wall)


def _child(backbone: str, task: str, fast: bool, img_size: int, reps: int, threads: int, bf16: bool) -> dict:
    import torch

    torch.set_num_threads(threads)
    from graspsam.modeling.fast_paths import set_fast_paths
    from graspsam.modeling.registry import build_graspsam

    set_fast_paths(fast)
    overrides = {} if img_size == 1024 else {"sam_overrides": {"img_size": img_size}}
    model = build_graspsam(f"graspsam_{backbone}_rein", **overrides)
    s = model.img_size
    g = torch.Generator().manual_seed(0)
    images = torch.randn(1, 3, s, s, generator=g)
    coords = torch.rand(1, 1, 10, 2, generator=g) * s
    labels = torch.ones(1, 1, 10, dtype=torch.long)
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)
    out: dict = {"backbone": backbone, "fast": fast, "img_size": s, "threads": threads, "bf16": bf16}
    if task == "ab":
        # Inference A/B in one process, plain and fast code alternating rep by rep, so that both see
        # the same machine load; best of reps each.
        model.eval()
        parts = {
            "encode": lambda: model.encode_image(images),
            "decode": lambda: model.decode(feats, coords, labels),
            "e2e": lambda: model.decode(model.encode_image(images), coords, labels),
        }
        best: dict = {m: {p: [float("inf"), float("inf")] for p in parts} for m in ("off", "on")}
        with torch.inference_mode(), autocast:
            feats = model.encode_image(images)
            for rep in range(reps + 1):  # rep 0 is the warm-up
                for mode in ("off", "on"):
                    set_fast_paths(mode == "on")
                    for part, fn in parts.items():
                        c0, t0 = time.process_time(), time.perf_counter()
                        fn()
                        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
                        if rep:
                            b = best[mode][part]
                            b[0], b[1] = min(b[0], cpu), min(b[1], wall)
        out.update(best)
    elif task == "infer":
        model.eval()
        with torch.inference_mode(), autocast:
            feats = model.encode_image(images)
            out["encode"] = _timed(lambda: model.encode_image(images), reps)
            out["decode"] = _timed(lambda: model.decode(feats, coords, labels), reps)
            out["e2e"] = _timed(lambda: model.decode(model.encode_image(images), coords, labels), reps)
            if bf16:  # the effect of reduced precision on the outputs, against float32
                low = model.decode(model.encode_image(images), coords, labels)
                with torch.autocast("cpu", enabled=False):
                    ref = model.decode(model.encode_image(images), coords, labels)
                out["bf16_max_abs_diff"] = {
                    k: (getattr(low, k).float() - getattr(ref, k)).abs().max().item()
                    for k in ("mask", "quality", "angle_cos", "angle_sin", "width")
                }
                out["fp32_max_abs"] = {
                    k: getattr(ref, k).abs().max().item()
                    for k in ("mask", "quality", "angle_cos", "angle_sin", "width")
                }
    else:
        from graspsam.training.config import LossConfig
        from graspsam.training.losses import GraspLoss

        h = s // 4
        mask = torch.zeros(1, 1, h, h)
        mask[..., h // 4 : h // 2, h // 4 : h // 2] = 1
        target = {
            "mask": mask,
            "quality": mask,
            "angle_cos": torch.ones_like(mask),
            "angle_sin": 0 * mask,
            "width": 0.2 * mask,
        }
        crit = GraspLoss(LossConfig())
        opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
        model.train()

        def step() -> None:
            opt.zero_grad(set_to_none=True)
            with autocast:
                loss = crit(model(images, coords, labels), target).total
            loss.backward()
            opt.step()

        out["train"] = _timed(step, reps)
    out["peak_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backbones", default="mobile_sam,efficient_sam_vitt")
    ap.add_argument(
        "--tasks",
        default="ab,train",
        help="comma list of ab (inference, plain and fast alternating in one process), infer, train",
    )
    ap.add_argument("--modes", default="off,on", help="fast paths for infer/train: comma list of off, on")
    ap.add_argument("--image-size", dest="img_size", type=int, default=1024)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--bf16", action="store_true", help="bfloat16 autocast")
    ap.add_argument("--json", default=None)
    ap.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a._child:
        backbone, task, mode = a._child.split(":")
        r = _child(backbone, task, mode == "on", a.img_size, a.reps, a.threads, a.bf16)
        print("RESULT " + json.dumps(r))
        return
    rows = []
    print(f"{'backbone':<20}{'part':<8}{'fast':<6}{'cpu s':>8}{'wall s':>8}{'peak GB':>9}")
    for backbone in a.backbones.split(","):
        for task in a.tasks.split(","):
            for mode in ["ab"] if task == "ab" else a.modes.split(","):
                cmd = [
                    sys.executable,
                    __file__,
                    "--_child",
                    f"{backbone}:{task}:{mode}",
                    "--image-size",
                    str(a.img_size),
                    "--reps",
                    str(a.reps),
                    "--threads",
                    str(a.threads),
                ]
                cmd += ["--bf16"] if a.bf16 else []
                proc = subprocess.run(cmd, capture_output=True, text=True)
                line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
                if proc.returncode or not line:
                    raise SystemExit(f"{backbone} {task} {mode} failed:\n{proc.stderr}")
                r = json.loads(line[0][7:])
                rows.append(r)
                for part in ("encode", "decode", "e2e", "train"):
                    for m, res in ((mode, r), ("off", r.get("off", {})), ("on", r.get("on", {}))):
                        if part not in res:
                            continue
                        cpu, wall = res[part]
                        print(f"{backbone:<20}{part:<8}{m:<6}{cpu:>8.3f}{wall:>8.3f}{r['peak_gb']:>9.2f}")
                if "bf16_max_abs_diff" in r:
                    print(
                        "  bf16 vs float32, max |diff| (max |float32|): "
                        + ", ".join(
                            f"{k} {d:.3g} ({r['fp32_max_abs'][k]:.3g})"
                            for k, d in r["bf16_max_abs_diff"].items()
                        )
                    )
    if a.json:
        from graspsam.utils.io import write_json

        write_json(rows, a.json)


if __name__ == "__main__":
    main()
