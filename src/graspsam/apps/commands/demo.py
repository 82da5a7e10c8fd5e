"""graspsam demo: the main job on the bundled model and the example scene shipped in the package.

For every object of graspsam/assets/example_scene.json it prompts with a click (one point) and with
the object's box, all decoded in batched calls on one encoded image, lifts each grasp to a 6-DoF pose
with the example depth and intrinsics, and writes demo_points.png, demo_boxes.png and demo.json into
--out. --rerank reorders the grasps by the bundled grasp-outcome model on the example depth first
(graspsam.inference.reranker).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from graspsam.apps.commands.common import UsageError, load_model_for_command
from graspsam.apps.commands.predict import load_depth, load_rgb, make_report, make_reranker, overlay
from graspsam.inference.pipeline import predict_grasps
from graspsam.structures.prompts import Prompt
from graspsam.utils.io import write_json

HELP = "run the bundled model on the bundled example scene (overlays + JSON with poses)"
ASSETS = Path(__file__).resolve().parents[2] / "assets"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "demo", help=HELP, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--out", default="outputs/demo", help="output folder (default outputs/demo)")
    p.add_argument(
        "--model",
        default="graspsam_default",
        help="model to use instead of the bundled graspsam_default (name or checkpoint)",
    )
    p.add_argument("--top-k", type=int, default=3, help="grasps per prompt (default 3)")
    p.add_argument("--rerank", nargs="?", const="grasp_outcome_default", default=None, metavar="MODEL",
                   help="rerank the grasps with a grasp-outcome model on the example depth (default: the "
                   "bundled grasp_outcome_default)")
    p.add_argument("--precision", choices=("float32", "bfloat16", "int8"), default="float32",
                   help="int8: the image encoder's linear layers quantised (CPU; not float32-exact)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=None, metavar="OUT", help="also write the report here ('-' = stdout)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from PIL import Image

    from graspsam.inference import GraspPredictor

    meta_path = ASSETS / "example_scene.json"
    if not meta_path.is_file():
        raise UsageError(f"the example scene is missing from this installation ({meta_path})")
    meta = json.loads(meta_path.read_text())
    image = load_rgb(ASSETS / meta["image"])
    depth = load_depth(ASSETS / meta["depth"])
    model = load_model_for_command(args.model, device=args.device)
    predictor = GraspPredictor(model, device=args.device, precision=args.precision)
    reranker = make_reranker(args.rerank, args.device) if args.rerank else None

    objects = meta["objects"]
    point_prompts = [
        Prompt(point_coords=[o["point"]], point_labels=[1], meta={"object": o["name"]}) for o in objects
    ]
    box_prompts = [Prompt(box=o["box"], meta={"object": o["name"]}) for o in objects]
    t0 = time.perf_counter()
    predictor.set_image(image, depth=depth)
    try:
        prediction = predict_grasps(
            predictor, point_prompts + box_prompts, top_k=args.top_k, reranker=reranker, depth=depth,
            intrinsics=meta["intrinsics"], depth_scale=meta["depth_scale"],
        )
    except ValueError as exc:  # e.g. --top-k 0
        raise UsageError(str(exc)) from None
    elapsed = (time.perf_counter() - t0) * 1e3
    results = prediction.results

    args.image = str(ASSETS / meta["image"])
    report = make_report(args, image, prediction.items)
    for item, o in zip(report["results"], objects + objects, strict=True):
        item["object"] = o["name"]
    report["end_to_end_ms"] = elapsed
    report["reranked_by"] = args.rerank
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n = len(objects)
    Image.fromarray(overlay(image, results[:n])).save(out / "demo_points.png")
    Image.fromarray(overlay(image, results[n:])).save(out / "demo_boxes.png")
    write_json(report, out / "demo.json")
    write_json(report, args.json)

    print(
        f"model {args.model}: {n} objects x (point, box) = {2 * n} prompts on one image in {elapsed:.0f} ms "
        f"(encode {results[0].timings['encode']:.0f} ms once)"
    )
    for item in report["results"][:n]:
        pose = next((p for p in item.get("poses", []) if p["valid"]), None)
        where = (
            f"pose ({', '.join(f'{v:.3f}' for v in pose['position'])}) m, "
            f"opening {pose['width_m'] * 100:.1f} cm"
            if pose
            else "no grasp"
        )
        print(f"  {item['object']:<14} point prompt: {len(item['grasps'])} grasp(s); best {where}")
    print(f"wrote {out / 'demo_points.png'}, {out / 'demo_boxes.png'} and {out / 'demo.json'}")
    return 0
