"""The picture of docs/sim.md: annotated scenes rendered plain and with randomised appearance.

    python scripts/appearance_examples.py MANIFEST [MANIFEST ...] --out docs/images/sim_appearance.png
        [--appearance PRESET|YAML] [--set KEY=VALUE ...]

One row per manifest (its first scene with a successful trial): the plain render, then renders with
the ``randomized`` preset (or ``--appearance``, with ``--set`` overriding its keys) at seeds 0, 1, 2,
...; the positive rectangles of the first object drawn on each, where the render put them.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import yaml
from PIL import Image, ImageDraw

from graspsam.sim.appearance import AppearanceConfig, load_appearance
from graspsam.sim.manifest import read_manifest
from graspsam.sim.render import RenderConfig, SceneRenderer


def _tile(renderer: SceneRenderer, record: dict, size: int) -> Image.Image:
    from graspsam.data.grasp_anything import GraspAnythingDataset
    from graspsam.data.jacquard import JacquardDataset

    renderer.render(record)
    root = renderer.out
    if renderer.kind == "single":
        sample = JacquardDataset(root, split="all")[0]
    else:
        sample = GraspAnythingDataset(root, split="all")[0]
    image = Image.fromarray(sample["image"]).convert("RGB")
    draw = ImageDraw.Draw(image)
    grasps = sample["grasps"]
    for corners in grasps.corners[:6]:
        draw.polygon([tuple(map(float, p)) for p in corners], outline=(255, 40, 40))
    return image.resize((size, size), Image.BILINEAR)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("manifests", nargs="+")
    parser.add_argument("--out", required=True)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--appearance", default="randomized", help="a preset name or a YAML file")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a key of the appearance (YAML value): object_parts_probability=1")
    args = parser.parse_args(argv)
    look = load_appearance(args.appearance)
    if args.set:
        values = dict(look.to_dict())
        for item in args.set:
            key, sep, value = item.partition("=")
            if not sep:
                parser.error(f"--set needs KEY=VALUE, got {item!r}")
            values[key] = yaml.safe_load(value)
        look = AppearanceConfig.from_dict(values)
    rows = []
    for path in args.manifests:
        m = read_manifest(path)
        record = next(s for s in m.scenes
                      if "error" not in s and any("lifted" in g["outcomes"] for g in s["grasps"][:1]))
        looks = [None] + [look] * args.seeds
        row = []
        for k, tile_look in enumerate(looks):
            with tempfile.TemporaryDirectory() as tmp:
                renderer = SceneRenderer(tmp, m.header["generator"],
                                         RenderConfig(appearance=tile_look, seed=max(k - 1, 0)))
                try:
                    row.append(_tile(renderer, record, args.size))
                finally:
                    renderer.close()
        rows.append(row)
    canvas = Image.new("RGB", (args.size * len(rows[0]), args.size * len(rows)), "white")
    for i, row in enumerate(rows):
        for j, tile in enumerate(row):
            canvas.paste(tile, (j * args.size, i * args.size))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    canvas.save(args.out, optimize=True)
    print(f"{args.out}: {len(rows)} scenes x {len(rows[0])} renders ({np.prod(canvas.size)} px)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
