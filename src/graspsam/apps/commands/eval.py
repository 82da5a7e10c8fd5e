"""graspsam eval: success rates on Base / New / H for models, datasets and prompt types."""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any

from graspsam.apps.commands.common import UsageError, add_deprecated_alias, canonical_prompt_kind
from graspsam.evaluation.engine import TextPrompts, evaluate, format_table
from graspsam.evaluation.test_sets import build_test_set, read_test_sets
from graspsam.inference.language import LanguageModelUnavailable
from graspsam.utils.io import write_json

# The prompt kinds (graspsam.structures.prompts.PROMPT_KINDS) the evaluation engine makes from masks.
PROMPTS = ("1point", "3points", "5points", "10points", "box", "text")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "eval",
        help="success rate (top-1/top-k) on Base, New and H, laid out like the paper's tables",
        description="Evaluate detectors on the Base and New test splits of one or more datasets. "
        "--model takes a registered detector (oracle, ggcnn, grconvnet, graspsam...), a registered model "
        "(graspsam_default...) or a checkpoint folder.",
    )
    p.add_argument("--model", action="append", required=True, metavar="NAME|CHECKPOINT")
    p.add_argument(
        "--data",
        action="append",
        required=True,
        metavar="FORMAT:ROOT|SETS.yaml",
        help="a benchmark folder, scored on --splits; or a YAML file whose 'test_sets' name each set's "
        "Base and New folders (graspsam.evaluation.test_sets), e.g. configs/default_model/eval.yaml",
    )
    p.add_argument(
        "--prompt",
        default="10points",
        help=f"one or more (comma-separated) of {', '.join(PROMPTS)}; default 10points",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--top-k", default="1", help="comma-separated k values, e.g. 1,5 (first one is the headline)"
    )
    p.add_argument("--splits", default="base,new", help="comma-separated splits (default base,new)")
    p.add_argument("--max-samples", type=int, default=None, help="per split, for quick looks")
    p.add_argument("--device", default="cpu")
    p.add_argument("--sam-checkpoint", default=None, help="SAM weights for the two-stage baselines")
    p.add_argument(
        "--sam-backbone",
        default=None,
        help="backbone of --sam-checkpoint (default efficient_sam_vitt, as the paper)",
    )
    p.add_argument("--depth", default=None, choices=("perfect", "stereo"),
                   help="hand the detectors the datasets' depth (Jacquard's perfect or stereo depth; "
                   "the simulator's folders have 'perfect' in both layouts)")
    p.add_argument("--rerank", nargs="?", const="grasp_outcome_default", default=None, metavar="MODEL",
                   help="rerank each model's grasps by a grasp-outcome model (default: the bundled "
                   "grasp_outcome_default); needs --depth and datasets with camera intrinsics (the "
                   "simulator's camera files)")
    p.add_argument("--zoom", type=float, default=None, metavar="K",
                   help="object zoom: answer each prompt again on a square crop K times the longer side of "
                   "the first answer's mask (K >= 1; default: off); for objects that are small in the "
                   "image (docs/inference.md)")
    p.add_argument("--zoom-max-side", type=float, default=None, metavar="F",
                   help="with --zoom: zoom only objects whose first answer's mask box has a longer side "
                   "of at most F times the image's longer side (0 < F <= 1; default: every object)")
    p.add_argument("--tta", action="store_true",
                   help="test-time augmentation: every model's grasp maps averaged over the 8 flips / "
                   "quarter turns of its input (GraspSAM and the two-stage baselines alike)")
    p.add_argument("--postprocess", choices=("default", "paper"), default="default",
                   help="GraspSAM maps -> grasps: 'default' (at the map resolution, angle smoothed as a "
                   "vector) or 'paper' (the official eval.py decoding: x4 nearest upsampling, the angle "
                   "map smoothed; the two-stage baselines then also smooth the angle map)")
    p.add_argument(
        "--mask-iou-threshold",
        type=float,
        default=None,
        help="also fail a prediction whose mask has IoU below this with the prompted object's mask "
        "(off by default, as in the papers' metric; wrong_object is reported either way)",
    )
    p.add_argument("--json", default=None, metavar="OUT", help="write the results as JSON ('-' = stdout)")
    p.add_argument("--pictures", default=None, metavar="DIR",
                   help="one picture per scored sample (the image, the labelled rectangles, the prompt, "
                   "the predicted mask and top-k grasps), DIR/<model>/<dataset>/<prompt>/"
                   "<split>_<index>_<hit|miss>.jpg")
    quiet = p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_deprecated_alias(p, "--no-progress", quiet)
    p.set_defaults(func=run)


def _folder_name(text: str) -> str:
    """A model or dataset spec as one folder name (a checkpoint path's separators replaced)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_.") or "_"


def _parse_ints(text: str, name: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"{name} must be comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise UsageError(f"{name} must be positive integers, got {text!r}")
    return values


def run(args: argparse.Namespace) -> int:
    prompts = [canonical_prompt_kind(p, PROMPTS) for p in args.prompt.split(",") if p.strip()]
    if not prompts:
        raise UsageError(f"--prompt {args.prompt!r}: choose from {', '.join(PROMPTS)}")
    top_k = _parse_ints(args.top_k, "--top-k")
    if args.mask_iou_threshold is not None and not 0.0 <= args.mask_iou_threshold <= 1.0:
        raise UsageError(f"--mask-iou-threshold must be in [0, 1], got {args.mask_iou_threshold}")
    if args.rerank and args.depth is None:
        raise UsageError("--rerank needs --depth (the outcome model reads metric depth)")
    splits = [s.strip() for s in args.splits.split(",") if s.strip()]

    test_sets: dict[str, dict[str, Any]] = {}  # --data spec -> its sets, for YAML files
    for spec in args.data:
        if spec.endswith((".yaml", ".yml")):
            if args.splits != "base,new":
                raise UsageError(
                    f"--splits does not apply to {spec}: its sets name their Base and New folders"
                )
            try:
                test_sets[spec] = read_test_sets(spec)
            except ValueError as exc:
                raise UsageError(f"--data {exc}") from None
        elif ":" not in spec:
            raise UsageError(f"--data {spec!r} must be FORMAT:ROOT (e.g. jacquard:/data/jacquard) or a "
                             "test-set YAML file")
    if "text" in prompts:
        try:
            import graspsam.inference.language  # noqa: F401
        except ImportError as exc:
            raise UsageError(
                f"--prompt text needs the language prompt path (graspsam.inference.language): {exc}"
            ) from None

    from graspsam.data import build_dataset
    from graspsam.inference.detector_registry import build_detector

    detectors = []
    for spec in args.model:
        kwargs: dict[str, Any] = {}
        if args.device != "cpu":
            kwargs["device"] = args.device
        if args.sam_checkpoint:
            kwargs["sam_checkpoint"] = args.sam_checkpoint
        if args.sam_backbone:
            kwargs["sam_backbone"] = args.sam_backbone
        if args.tta:
            kwargs["tta"] = True
        if args.zoom is not None:
            kwargs["zoom"] = args.zoom
        if args.zoom_max_side is not None:
            kwargs["zoom_max_side"] = args.zoom_max_side
        if args.postprocess != "default":
            kwargs["postprocess"] = args.postprocess
        try:
            det = build_detector(spec, rerank=args.rerank, **kwargs)
        except (ValueError, FileNotFoundError) as exc:
            raise UsageError(f"--model {spec}: {exc}") from None
        detectors.append((spec, det))

    text_prompts = None
    if "text" in prompts:

        text_prompts = TextPrompts()  # one Grounding DINO for every model and dataset

    # (--data spec, row label, {split: dataset}), every folder opened before any model runs
    datasets: list[tuple[str, str, dict[str, Any]]] = []
    for spec in args.data:
        try:
            if spec in test_sets:
                for name, set_spec in test_sets[spec].items():
                    datasets.append((spec, name, build_test_set(set_spec, depth=args.depth)))
            else:
                fmt, _, root = spec.partition(":")
                data = {s: build_dataset(fmt, root, split=s, depth=args.depth) for s in splits}
                datasets.append((spec, fmt, data))
        except (ValueError, FileNotFoundError) as exc:
            raise UsageError(f"--data {spec}: {exc}") from None
    results = []
    for spec, label, data in datasets:
        for model_spec, det in detectors:
            for prompt in prompts:
                pictures = None
                if args.pictures is not None:
                    pictures = Path(args.pictures) / _folder_name(model_spec) / _folder_name(label) / prompt
                try:
                    r = evaluate(
                        det,
                        data,
                        prompt=prompt,
                        seed=args.seed,
                        top_k=top_k,
                        dataset_name=label,
                        max_samples=args.max_samples,
                        progress=not args.quiet,
                        text_prompts=text_prompts,
                        metric_kwargs={"mask_iou_threshold": args.mask_iou_threshold},
                        pictures=pictures,
                    )
                except LanguageModelUnavailable as exc:
                    raise UsageError(f"--prompt text: {exc}") from None
                except ValueError as exc:
                    if args.rerank is None:
                        raise
                    raise UsageError(f"--rerank on --data {spec}: {exc}") from None
                r.model = model_spec + (" (TTA)" if args.tta else "") + (
                    f" (zoom {args.zoom:g})" if args.zoom is not None else "") + (
                    f" (zoom max side {args.zoom_max_side:g})" if args.zoom_max_side is not None else "")
                results.append(r)
    print(format_table(results))
    if len(top_k) > 1:
        for k in top_k[1:]:
            print(f"top-{k}:")
            print(format_table(results, k=k))
    first = results[0].to_dict()
    report = {
        "base": first["base"],
        "new": first["new"],
        "h": first["h"],
        "model": first["model"],
        "dataset": first["dataset"],
        "prompt": first["prompt"],
        "seed": args.seed,
        "top_k": first["top_k"],
        "results": [r.to_dict() for r in results],
    }
    write_json(report, args.json)
    return 0
