"""Training and evaluation throughput of GraspSAM on the CPU: samples/s and peak memory.

One training step = forward + the paper's loss + backward + AdamW step, float32 (or --precision bf16),
at a stated image size and batch, with --threads torch threads (2 = the issue's reference machine).
Each configuration runs in its own process so its peak resident memory (ru_maxrss) is its own.
``none+cache`` is the no-adapter model once the frozen encoder's outputs are cached (epochs >= 2).
Random SAM weights (no download): speed and memory do not depend on the values.

Per-step figures are the **median** over ``--steps`` timed steps after ``--warmup`` steps (default 2):
the second step still pays for one-off work (the first optimiser step's state, allocator growth;
measured here at 1 thread: 2.36 CPU s against 2.27-2.30 for the later ones), and a mean over three
steps is pulled up by any step a shared machine disturbs. Every step's wall and CPU seconds are in
the JSON. Only this machine's figures are printed: ratios to the official code come from
``benchmarks/official_side_by_side.py --official DIR``, which measures both here.

    python benchmarks/train_throughput.py --image-size 1024 --batch 1 --steps 3
    python benchmarks/train_throughput.py --image-size 512 --backbones mobile_sam --json out.json
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time


def _one(
    backbone: str,
    adapter: str,
    img_size: int,
    batch: int,
    steps: int,
    threads: int,
    precision: str,
    cache: bool,
    eval_images: int,
    reuse_memory: bool,
    warmup: int = 2,
) -> dict:
    if reuse_memory:  # what `graspsam train` does on a CPU run (trainer.reuse_cpu_memory)
        from graspsam.utils.cpu_memory import reuse_freed_memory

        if not reuse_freed_memory():
            raise SystemExit("--reuse-cpu-memory needs glibc (Linux); pass --no-reuse-cpu-memory")
    import torch

    torch.set_num_threads(threads)
    from graspsam.training.config import LossConfig
    from graspsam.training.losses import GraspLoss
    from graspsam.training.module import build_graspsam_at

    torch.manual_seed(0)
    model = build_graspsam_at(f"graspsam_{backbone}_{adapter}", None if img_size == 1024 else img_size)
    s = model.img_size
    h = s // 4
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-5)
    crit = GraspLoss(LossConfig())
    images = torch.randn(batch, 3, s, s)
    coords = torch.randint(0, s, (batch, 1, 10, 2)).float()
    labels = torch.ones(batch, 1, 10, dtype=torch.long)
    mask = torch.zeros(batch, 1, h, h)
    mask[..., h // 4 : h // 2, h // 4 : h // 2] = 1
    target = {
        "mask": mask,
        "quality": mask,
        "angle_cos": torch.ones_like(mask),
        "angle_sin": 0 * mask,
        "width": 0.2 * mask,
    }
    cached = None
    if cache:
        from graspsam.training.config import TrainConfig
        from graspsam.training.module import GraspModule

        split = GraspModule(TrainConfig(), model=model)._frozen_split()
        if split is None:
            raise SystemExit("caching applies only without an adapter")
        with torch.no_grad():
            cached = split[0](images)
        complete = split[1]
    model.train()
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        with autocast:
            feats = complete(cached) if cached is not None else model.encode_image(images)
            out = model.decode(feats, coords, labels)
            loss = crit(out, target).total
        loss.backward()
        opt.step()

    for _ in range(warmup):  # allocations, the optimiser's state, first-call overheads
        step()
    walls, cpus = [], []
    for _ in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        step()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    dt = statistics.median(walls)
    # CPU seconds per step over all threads: on a busy shared machine wall time overstates the cost;
    # cpu_s / threads is what the step would take with the threads to itself.
    cpu = statistics.median(cpus)
    result = {
        "backbone": backbone,
        "adapter": adapter + ("+cache" if cache else ""),
        "img_size": s,
        "batch": batch,
        "threads": threads,
        "precision": precision,
        "reuse_cpu_memory": reuse_memory,
        "warmup_steps": warmup,
        "train_s_per_step": dt,
        "train_cpu_s_per_step": cpu,
        "train_s_each_step": walls,
        "train_cpu_s_each_step": cpus,
        "train_samples_per_s": batch / dt,
        "trainable_params": sum(p.numel() for p in params),
    }
    if eval_images:
        from graspsam.structures.grasp_maps import decode_grasp_maps

        model.eval()
        with torch.no_grad():
            x = images[:1]
            model.decode(model.encode_image(x), coords[:1], labels[:1])
            t0 = time.perf_counter()
            for _ in range(eval_images):
                o = model.decode(model.encode_image(x), coords[:1], labels[:1])
                decode_grasp_maps(
                    o.quality,
                    o.angle_cos,
                    o.angle_sin,
                    o.width,
                    width_scale=model.width_scale,
                    stride=4,
                    top_k=1,
                )
            result["eval_samples_per_s"] = eval_images / (time.perf_counter() - t0)
    result["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--image-size", dest="img_size", type=int, default=1024)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--steps", type=int, default=3, help="timed steps (the median is reported)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed steps first (default 2)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    ap.add_argument("--backbones", default="mobile_sam,efficient_sam_vitt")
    ap.add_argument("--adapters", default="rein,none,none+cache")
    ap.add_argument("--eval-images", type=int, default=2)
    ap.add_argument("--json", default=None)
    ap.add_argument("--reuse-cpu-memory", action=argparse.BooleanOptionalAction, default=True,
                    help="glibc malloc reuses freed memory, as `graspsam train` sets on CPU (default on)")
    ap.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a._child:
        backbone, adapter = a._child.split(":")
        cache = adapter.endswith("+cache")
        r = _one(
            backbone,
            adapter.removesuffix("+cache"),
            a.img_size,
            a.batch,
            a.steps,
            a.threads,
            a.precision,
            cache,
            a.eval_images,
            a.reuse_cpu_memory,
            a.warmup,
        )
        print("RESULT " + json.dumps(r))
        return
    rows = []
    print(
        f"{'backbone':<20}{'adapter':<12}{'size':>5}{'batch':>6}{'s/step':>9}{'cpu s/step':>11}"
        f"{'samples/s':>11}{'peak GB':>9}{'eval/s':>8}"
    )
    for backbone in a.backbones.split(","):
        for adapter in a.adapters.split(","):
            cmd = [
                sys.executable,
                __file__,
                "--_child",
                f"{backbone}:{adapter}",
                "--image-size",
                str(a.img_size),
                "--batch",
                str(a.batch),
                "--steps",
                str(a.steps),
                "--warmup",
                str(a.warmup),
                "--threads",
                str(a.threads),
                "--precision",
                a.precision,
                "--eval-images",
                str(a.eval_images),
                "--reuse-cpu-memory" if a.reuse_cpu_memory else "--no-reuse-cpu-memory",
            ]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
            if proc.returncode or not line:
                print(f"{backbone:<20}{adapter:<12} failed: {proc.stderr.strip().splitlines()[-1:]}")
                continue
            r = json.loads(line[0][7:])
            rows.append(r)
            print(
                f"{backbone:<20}{r['adapter']:<12}{r['img_size']:>5}{r['batch']:>6}{r['train_s_per_step']:>9.2f}"
                f"{r['train_cpu_s_per_step']:>11.2f}{r['train_samples_per_s']:>11.3f}{r['peak_rss_gb']:>9.2f}"
                f"{r.get('eval_samples_per_s', 0):>8.2f}"
            )
    if a.json:
        from graspsam.utils.io import write_json

        write_json({"rows": rows}, a.json)


if __name__ == "__main__":
    main()
