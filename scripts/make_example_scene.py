"""Render the demo's example scene in the simulated world (the domain the bundled model knows).

Four New-split objects (never seen in training), top-down, 512 px, with depth in
millimetres and the camera intrinsics. Writes ``src/graspsam/assets/example_scene.{png,json}`` and
``example_depth.png``. Deterministic for ``--seed``.

    python scripts/make_example_scene.py --seed 5 --objects 4
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image

from graspsam.sim.camera import CameraRandomization
from graspsam.sim.objects import random_urdf_objects
from graspsam.sim.scenes import SceneConfig, build_scene
from graspsam.sim.world import World

ASSETS = Path(__file__).resolve().parents[1] / "src" / "graspsam" / "assets"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--objects", type=int, default=4)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--out", type=Path, default=ASSETS)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    pool = random_urdf_objects("new")
    picks = [pool[i] for i in rng.choice(len(pool), size=args.objects, replace=False)]
    config = SceneConfig(
        kind="clutter",
        image_size=args.size,
        min_objects=args.objects,
        max_objects=args.objects,
        clutter_area=0.12,
        camera=CameraRandomization(distance=(0.5, 0.5), max_tilt_deg=0.0, target_jitter=0.0),
    )
    world = World()
    try:
        scene = build_scene(world, picks, config, seed=args.seed)
    finally:
        world.close()
    args.out.mkdir(parents=True, exist_ok=True)
    Image.fromarray(scene.rgb).save(args.out / "example_scene.png")
    depth_mm = np.nan_to_num(scene.depth * 1000.0, nan=0.0).clip(0, 65535).astype(np.uint16)
    Image.fromarray(depth_mm).save(args.out / "example_depth.png")
    k = scene.camera.intrinsics
    objects = []
    for i, obj in enumerate(scene.objects):
        mask = scene.mask(i)
        ys, xs = np.nonzero(mask)
        # The click: the mask pixel nearest the mask's centroid, so it lies on the object.
        cy, cx = ys.mean(), xs.mean()
        j = int(np.argmin((ys - cy) ** 2 + (xs - cx) ** 2))
        objects.append(
            {
                "name": obj.text,
                "object": obj.name,
                "split": obj.split,
                "point": [int(xs[j]), int(ys[j])],
                "box": [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())],
            }
        )
    meta = {
        "image": "example_scene.png",
        "depth": "example_depth.png",
        "depth_scale": 0.001,
        "intrinsics": {
            "fx": float(k[0, 0]), "fy": float(k[1, 1]), "cx": float(k[0, 2]), "cy": float(k[1, 2])
        },
        "note": f"Rendered by scripts/make_example_scene.py --seed {args.seed}: New-split pybullet objects, "
        "top-down camera 0.5 m above the table. Depth is uint16 millimetres, 0 = invalid.",
        "objects": objects,
    }
    (args.out / "example_scene.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"wrote {args.out}/example_scene.png with {len(objects)} objects")


if __name__ == "__main__":
    main()
