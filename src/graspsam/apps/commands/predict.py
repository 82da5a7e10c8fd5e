"""graspsam predict IMAGE: grasps for points, boxes or text on one image -> overlay PNG + JSON.

Prompt flags: every --point / --neg-point belongs to one point prompt (like clicks on one object in
SAM); each --box is its own prompt, except that points plus exactly one box form one mixed prompt;
--text grounds a phrase with Grounding DINO; --all-objects is the category-agnostic mode ("A rigid
object."). Several prompts share one encoded image and are decoded in one batched call. With --depth
and --intrinsics each grasp also gets a 6-DoF pose, and --rerank reorders the grasps by the
grasp-outcome model (graspsam.inference.reranker).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from graspsam.apps.commands.common import UsageError, load_model_for_command
from graspsam.inference.language import (
    DEFAULT_GROUNDING_MODEL,
    GroundingDINO,
    LanguageModelUnavailable,
    NoObjectDetected,
)
from graspsam.inference.pipeline import predict_grasps
from graspsam.structures.prompts import Prompt, PromptError
from graspsam.utils.io import write_json

HELP = "grasps for point / box / text prompts on one image (overlay PNG + JSON)"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "predict", help=HELP, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("image", help="RGB image file (PNG, JPEG, ...)")
    add_prompt_arguments(p)
    add_model_arguments(p)
    add_depth_arguments(p)
    p.add_argument("--rerank", nargs="?", const="grasp_outcome_default", default=None, metavar="MODEL",
                   help="rerank the grasps with a grasp-outcome model (default: the bundled "
                        "grasp_outcome_default); needs --depth and --intrinsics")
    p.add_argument("--top-k", type=int, default=1, help="grasps per prompt (default 1)")
    p.add_argument(
        "--out", default="runs/predict", help="folder for the overlay and JSON (default runs/predict)"
    )
    p.add_argument("--json", default=None, metavar="OUT", help="also write the report here ('-' = stdout)")
    p.set_defaults(func=run)


def add_prompt_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("prompts (original image pixels)")
    g.add_argument(
        "--point", action="append", default=[], metavar="X,Y", help="foreground point (repeatable)"
    )
    g.add_argument("--neg-point", action="append", default=[], metavar="X,Y", help="background point")
    g.add_argument(
        "--box", action="append", default=[], metavar="X1,Y1,X2,Y2", help="box prompt (repeatable)"
    )
    g.add_argument("--text", action="append", default=[], help="text prompt, grounded by Grounding DINO")
    g.add_argument(
        "--all-objects",
        action="store_true",
        help='category-agnostic: grasp every box Grounding DINO finds for "A rigid object."',
    )


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("model")
    g.add_argument(
        "--model",
        default="graspsam_default",
        help="checkpoint folder / .safetensors, bundled or registered name (default graspsam_default)",
    )
    g.add_argument(
        "--grounding-model",
        default=None,
        help="Grounding DINO folder or hub id for text prompts (default IDEA-Research/grounding-dino-tiny)",
    )
    g.add_argument("--box-threshold", type=float, default=0.35, help="Grounding DINO box threshold")
    g.add_argument("--precision", choices=("float32", "bfloat16", "int8"), default="float32",
                   help="int8: the image encoder's linear layers quantised (CPU; not float32-exact)")
    g.add_argument("--device", default="cpu")
    g.add_argument("--mask-gate", action="store_true", help="only keep grasps inside the predicted mask")
    g.add_argument("--postprocess", choices=("default", "paper"), default="default",
                   help="maps -> grasps: 'default' (at the map resolution, angle smoothed as a vector) or "
                   "'paper' (the official eval.py decoding: x4 nearest upsampling, the angle map smoothed)")
    g.add_argument("--zoom-min-side", type=int, default=None, metavar="N",
                   help="with --zoom: the smallest side of a zoom crop in image pixels (default 64; a crop "
                   "smaller than the model's input is enlarged past the image's resolution)")
    g.add_argument("--zoom-max-side", type=float, default=None, metavar="F",
                   help="with --zoom: zoom only objects whose first answer's mask box has a longer side "
                   "of at most F times the image's longer side (0 < F <= 1; default: every object)")
    g.add_argument("--tta", action="store_true",
                   help="test-time augmentation: average the predictions of the 8 flips / quarter turns of "
                   "the input (8x the encoder and decoder time)")
    g.add_argument("--zoom", type=float, default=None, metavar="K",
                   help="object zoom: answer each prompt again on a square crop K times the longer side of "
                   "the first answer's mask (K >= 1; default: off); for objects that are small in the "
                   "image (docs/inference.md)")


def add_depth_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("robot poses")
    g.add_argument("--depth", default=None, help="depth image (.npy, 16-bit PNG, TIFF), same size as IMAGE")
    g.add_argument(
        "--depth-scale",
        type=float,
        default=None,
        help="metres per depth unit (default: 0.001 for integer images, 1 for float)",
    )
    g.add_argument(
        "--intrinsics",
        default=None,
        help="fx,fy,cx,cy or 9 numbers of K, or a JSON file with fx/fy/cx/cy or K",
    )
    g.add_argument(
        "--camera-to-base", default=None, help="JSON file or 16 numbers: 4x4 base <- camera transform"
    )


# --- parsing helpers (shared with demo / serve) ---------------------------------------------------


def parse_numbers(text: str, n: int | tuple[int, ...], what: str) -> list[float]:
    counts = (n,) if isinstance(n, int) else n
    try:
        values = [float(v) for v in text.replace(";", ",").split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"{what} {text!r}: expected {' or '.join(map(str, counts))} numbers") from None
    if len(values) not in counts or not all(np.isfinite(values)):
        raise UsageError(f"{what} {text!r}: expected {' or '.join(map(str, counts))} finite numbers")
    return values


def load_rgb(path: str | Path) -> np.ndarray:
    """An image file as HWC uint8 RGB (``graspsam.utils.images.read_rgb_file``: opaque alpha is
    dropped; transparent, grey or 16-bit files are refused with the reason)."""
    from graspsam.utils.images import read_rgb_file

    try:
        return read_rgb_file(path)
    except (FileNotFoundError, ValueError) as exc:
        raise UsageError(str(exc)) from None


def load_depth(path: str | Path) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"depth {path} does not exist")
    if path.suffix == ".npy":
        return np.load(path, allow_pickle=False)
    if path.suffix.lower() in (".tif", ".tiff"):
        try:
            import tifffile

            return tifffile.imread(path)
        except ImportError:
            pass
    from PIL import Image

    try:
        with Image.open(path) as im:
            return np.asarray(im).copy()
    except OSError as exc:
        raise UsageError(f"{path} is not a readable depth image: {exc}") from None


def parse_intrinsics(text: str) -> Any:
    path = Path(text)
    if path.suffix == ".json" or path.is_file():
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise UsageError(f"intrinsics file {text}: {exc}") from None
        return data.get("intrinsics", data) if isinstance(data, dict) else data
    return parse_numbers(text, (4, 9), "--intrinsics")


def parse_transform(text: str) -> np.ndarray:
    path = Path(text)
    if path.is_file():
        try:
            data = json.loads(path.read_text())
            data = data.get("T_base_cam", data) if isinstance(data, dict) else data
            return np.asarray(data, dtype=np.float64).reshape(4, 4)
        except (OSError, ValueError, TypeError) as exc:  # JSONDecodeError is a ValueError
            raise UsageError(f"--camera-to-base file {text}: expected a 4x4 matrix ({exc})") from None
    return np.asarray(parse_numbers(text, 16, "--camera-to-base")).reshape(4, 4)


def build_prompts(args: argparse.Namespace) -> list[Any]:

    pts = [parse_numbers(p, 2, "--point") for p in args.point]
    neg = [parse_numbers(p, 2, "--neg-point") for p in args.neg_point]
    boxes = [parse_numbers(b, 4, "--box") for b in args.box]
    prompts: list[Any] = []
    coords = pts + neg
    labels = [1] * len(pts) + [0] * len(neg)
    if coords and not pts:
        raise UsageError("--neg-point needs at least one --point (a prompt needs a foreground point)")
    if coords and len(boxes) == 1:
        prompts.append(Prompt(point_coords=coords, point_labels=labels, box=boxes[0]))
    else:
        if coords:
            prompts.append(Prompt(point_coords=coords, point_labels=labels))
        prompts.extend(Prompt(box=b) for b in boxes)
    prompts.extend(Prompt(text=t) for t in args.text)
    return prompts


def make_predictor(args: argparse.Namespace) -> Any:
    from graspsam.inference import GraspPredictor

    model = load_model_for_command(args.model, device=args.device)
    text_detector = None
    if getattr(args, "text", None) or getattr(args, "all_objects", False):

        try:
            text_detector = GroundingDINO(
                args.grounding_model or DEFAULT_GROUNDING_MODEL,
                box_threshold=args.box_threshold,
                device=args.device,
            )
        except LanguageModelUnavailable as exc:
            raise UsageError(str(exc)) from None
    min_side = getattr(args, "zoom_min_side", None)
    if min_side is not None and not args.zoom:
        raise UsageError("--zoom-min-side applies to the object zoom: give --zoom K with it")
    try:
        return GraspPredictor(
            model,
            device=args.device,
            text_detector=text_detector,
            precision=args.precision,
            mask_gate=args.mask_gate,
            tta=args.tta,
            zoom=args.zoom,
            zoom_max_side=args.zoom_max_side,
            postprocess=getattr(args, "postprocess", "default"),
            **({} if min_side is None else {"zoom_min_side": min_side}),
        )
    except ValueError as exc:  # an option's value out of range: a usage error that names it
        raise UsageError(str(exc)) from None


def overlay(image: np.ndarray, results: list[Any]) -> np.ndarray:
    """All results on one image, one colour per prompt."""
    from graspsam.inference.results import PALETTE, draw_grasps

    out = image
    for i, r in enumerate(results):
        out = draw_grasps(out, r.grasps, r.mask, color=PALETTE[i % len(PALETTE)], prompt=r.prompt)
    return out


def make_reranker(model: str, device: str) -> Any:
    """The grasp-outcome reranker ``model`` (a bundled name or a file); a bad file is a UsageError."""
    from graspsam.inference import GraspReranker
    from graspsam.modeling.weights import CheckpointError

    try:
        return GraspReranker(model, device=device)
    except CheckpointError as exc:
        raise UsageError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    from PIL import Image


    if args.top_k < 1:
        raise UsageError(f"--top-k must be >= 1, got {args.top_k}")
    image = load_rgb(args.image)
    try:
        prompts = build_prompts(args)
    except PromptError as exc:
        raise UsageError(str(exc)) from None
    if not prompts and not args.all_objects:
        raise UsageError("no prompt: give --point X,Y, --box X1,Y1,X2,Y2, --text TEXT or --all-objects")
    if (args.depth is None) != (args.intrinsics is None):
        raise UsageError("--depth and --intrinsics go together (poses need both)")
    if args.rerank and args.depth is None:
        raise UsageError("--rerank needs --depth and --intrinsics (the outcome model reads metric depth)")
    depth = load_depth(args.depth) if args.depth else None
    k = parse_intrinsics(args.intrinsics) if args.intrinsics else None
    t = parse_transform(args.camera_to_base) if args.camera_to_base else None
    predictor = make_predictor(args)
    reranker = make_reranker(args.rerank, args.device) if args.rerank else None
    try:
        predictor.set_image(image, depth=depth)
        prediction = predict_grasps(
            predictor, prompts, top_k=args.top_k, all_objects=args.all_objects, reranker=reranker,
            depth=depth, intrinsics=k, depth_scale=args.depth_scale, T_base_cam=t,
        )
    except NoObjectDetected as exc:
        report = {"image": str(args.image), "model": str(args.model), "success": False, "error": str(exc)}
        write_json(report, args.json)
        print(f"graspsam predict: failure: {exc}")
        return 1
    except (PromptError, ValueError) as exc:
        raise UsageError(str(exc)) from None

    results = prediction.results
    report = make_report(args, image, prediction.items)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = Path(args.image).stem
    Image.fromarray(overlay(image, results)).save(out / f"{stem}_grasps.png")
    write_json(report, out / f"{stem}_grasps.json")
    write_json(report, args.json)
    for i, r in enumerate(results):
        best = r.grasps.to_dict()["grasps"][:1]
        desc = (
            (
                f"centre ({best[0]['center'][0]:.1f}, {best[0]['center'][1]:.1f}) "
                f"angle {best[0]['angle_deg']:.1f} deg "
                f"opening {best[0]['width']:.1f} px quality {best[0]['quality']:.3f}"
            )
            if best
            else "no grasp"
        )
        print(f"prompt {i} ({r.prompt.kind}): {len(r.grasps)} grasp(s); best {desc}")
    print(f"wrote {out / f'{stem}_grasps.png'} and {out / f'{stem}_grasps.json'}")
    return 0


def make_report(args: argparse.Namespace, image: np.ndarray, items: list[dict[str, Any]]) -> dict[str, Any]:
    """The JSON report of one image: its results as ``predict_grasps`` gave them."""
    return {
        "image": str(getattr(args, "image", "")),
        "model": str(args.model),
        "image_size": list(image.shape[:2]),
        "success": True,
        "results": items,
    }
