"""Simulation throughput on this machine: scenes per minute and grasp trials per second.

    python benchmarks/sim_throughput.py [--single 8] [--clutter 3] [--image-size 512] [--workers 1]

Generates small datasets in a temporary folder (single-object Jacquard layout and cluttered
Grasp-Anything layout, the default annotation settings) and times them, then times bare grasp trials
on one settled object. Prints one line per measurement and, with ``--json OUT``, a report.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def bare_trials(n: int, seed: int = 0) -> dict[str, float]:
    """Trials per second of the gripper alone (one object, no rendering or writing in the loop)."""
    from graspsam.sim.annotate import sample_candidates
    from graspsam.sim.gripper import Gripper, world_grasp_from_pixels
    from graspsam.sim.objects import random_urdf
    from graspsam.sim.scenes import SceneConfig, build_scene
    from graspsam.sim.world import World

    with World() as world:
        scene = build_scene(world, [random_urdf(1)], SceneConfig(kind="single", image_size=256), seed)
        gripper = Gripper(world)
        cands = sample_candidates(scene, 0, n, np.random.default_rng(seed))
        grasps = world_grasp_from_pixels(cands, scene.depth, scene.camera, scene.heightmap)
        t0 = time.perf_counter()
        ok = 0
        for g in grasps:
            world.restore_settled()
            ok += gripper.execute(g, target=scene.objects[0].body).success
        dt = time.perf_counter() - t0
    return {"trials": n, "seconds": dt, "trials_per_second": n / dt, "positive_rate": ok / n}


def main() -> None:
    from graspsam.sim.generate import GenerateConfig, generate
    from graspsam.utils.io import write_json

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--single", type=int, default=8, help="single-object scenes to generate")
    ap.add_argument("--clutter", type=int, default=3, help="cluttered scenes to generate")
    ap.add_argument("--image-size", type=int, default=512)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--trials", type=int, default=40, help="bare grasp trials to time")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    report: dict[str, object] = {"image_size": args.image_size, "workers": args.workers}
    with tempfile.TemporaryDirectory() as tmp:
        for kind, n in (("single", args.single), ("clutter", args.clutter)):
            if n <= 0:
                continue
            t0 = time.perf_counter()
            s = generate(
                Path(tmp) / kind,
                GenerateConfig(
                    kind=kind, scenes=n, seed=args.seed, image_size=args.image_size, workers=args.workers
                ),
            )
            dt = time.perf_counter() - t0
            row = {
                "scenes": n,
                "seconds": round(dt, 2),
                "scenes_per_minute": round(60 * n / dt, 2),
                "trials": s["trials"],
                "trials_per_second": round(s["trials"] / dt, 2),
                "candidates": s["candidates"],
                "positives": s["positives"],
                "positive_rate_of_trials": s["positive_rate_of_trials"],
                "positive_rate_of_candidates": s["positive_rate_of_candidates"],
                "samples": s["samples"],
            }
            report[kind] = row
            print(
                f"{kind:8s}: {n} scenes in {dt:.1f} s = {row['scenes_per_minute']:.1f} scenes/min; "
                f"{s['trials']} trials = {row['trials_per_second']:.1f} trials/s (whole pipeline); "
                f"positives {s['positives']}/{s['trials']} trials, {s['positives']}/{s['candidates']} "
                f"candidates"
            )
    if args.trials > 0:
        bare = bare_trials(args.trials, args.seed)
        report["bare_trials"] = bare
        print(
            f"bare    : {bare['trials']} trials in {bare['seconds']:.2f} s = "
            f"{bare['trials_per_second']:.1f} trials/s (one object, physics only)"
        )
    write_json(report, args.json)


if __name__ == "__main__":
    main()
