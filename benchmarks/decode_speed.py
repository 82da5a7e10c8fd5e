"""Time ``decode_grasp_maps`` on 1024 x 1024 maps (the product goal: < 10 ms on CPU).

    python benchmarks/decode_speed.py [--threads 1] [--repeats 30]

Three maps: a GraspSAM-like one (the grasps of one object, low quality elsewhere), one with
grasps all over the image, and uniform noise (every pixel a candidate: the worst case). Prints the
median CPU time of the calling thread (robust on a shared machine) and the wall-clock min/median.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from scipy import ndimage

from graspsam.structures.grasp_maps import decode_grasp_maps, draw_grasp_maps
from graspsam.structures.grasps import Grasps


def _maps(grasps: Grasps, noise: np.ndarray) -> list[torch.Tensor]:
    m = draw_grasp_maps(grasps, (1024, 1024), width_scale=512)
    q = ndimage.gaussian_filter(m.quality, 3) * 0.95 + noise
    return [torch.from_numpy(a.astype(np.float32)) for a in (q, m.angle_cos, m.angle_sin, m.width)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)

    def grasps(n: int, lo: float, hi: float, wmax: float) -> Grasps:
        return Grasps(
            rng.uniform(lo, hi, (n, 2)),
            rng.uniform(-1.5, 1.5, n),
            rng.uniform(40, wmax, n),
            rng.uniform(10, 40, n),
            1,
        )

    low = rng.random((1024, 1024)).astype(np.float32) * 0.1
    z = torch.zeros(1024, 1024)
    cases = {
        "one object (GraspSAM-like)": _maps(grasps(50, 400, 600, 120), low),
        "grasps over the whole map": _maps(grasps(60, 60, 960, 150), low),
        "uniform noise (worst case)": [
            torch.from_numpy(rng.random((1024, 1024)).astype(np.float32)),
            z + 1,
            z,
            z + 0.2,
        ],
    }
    for name, (q, c, s, w) in cases.items():
        for k in (1, 5):
            decode_grasp_maps(q, c, s, w, width_scale=512, top_k=k)
            cpu, wall = [], []
            for _ in range(args.repeats):
                t0, c0 = time.perf_counter(), time.thread_time()
                decode_grasp_maps(q, c, s, w, width_scale=512, top_k=k)
                cpu.append(time.thread_time() - c0)
                wall.append(time.perf_counter() - t0)
            print(
                f"{name:28s} top_k={k}: CPU {np.median(cpu) * 1e3:6.2f} ms (median), "
                f"wall {min(wall) * 1e3:6.2f} min / {np.median(wall) * 1e3:6.2f} median ms"
            )


if __name__ == "__main__":
    main()
