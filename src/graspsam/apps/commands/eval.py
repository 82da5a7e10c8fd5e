"""graspsam eval: success rates on Base / New / H for models, datasets and prompt types."""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any

import numpy as np

from graspsam.apps.commands.common import UsageError, add_deprecated_alias, canonical_prompt_kind
from graspsam.evaluation.engine import (
    SEEDED_PROMPTS,
    EvalResult,
    TextPrompts,
    evaluate,
    format_table,
    mean_over_seeds,
)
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
    p.add_argument(
        "--seed",
        default="0",
        metavar="S|S1,S2|A-B",
        help="prompt seed(s): one (default 0), a comma-separated list or a range A-B (inclusive), e.g. "
        "0-9; with several, the clicks are drawn once per seed and the table gives the mean over the "
        "draws, followed by each seed's rate (a box or text prompt does not depend on the seed: one run)",
    )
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
    p.add_argument("--zoom-min-side", type=int, default=None, metavar="N",
                   help="with --zoom: the smallest side of a zoom crop in image pixels (default 64; a crop "
                   "smaller than the model's input is enlarged past the image's resolution)")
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


SEED_FORMS = "give integers >= 0, a list (0,1,2) or a range (0-9)"


def parse_seeds(text: str) -> list[int]:
    """``"0"``, ``"0,3,5"``, ``"0-9"`` or a mix (``"0-4,9"``) -> the seeds, in order, each once."""
    seeds: list[int] = []
    for part in (t.strip() for t in str(text).split(",")):
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            values = list(range(int(lo), int(hi) + 1)) if sep else [int(part)]
        except ValueError:
            raise UsageError(f"--seed {text!r}: {SEED_FORMS}") from None
        if sep and not values:
            raise UsageError(f"--seed {text!r}: the range {part} is empty (write it low-high)")
        seeds.extend(values)
    if not seeds or min(seeds) < 0:
        raise UsageError(f"--seed {text!r}: {SEED_FORMS}")
    if len(set(seeds)) != len(seeds):
        raise UsageError(f"--seed {text!r} names a seed twice")
    return seeds


def _seed_text(seeds: list[int]) -> str:
    if len(seeds) > 2 and seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}-{seeds[-1]}"
    return ",".join(map(str, seeds))


def _seed_lines(cells: list[EvalResult]) -> list[str]:
    """Each averaged cell's headline rate per seed, with the spread."""
    lines = []
    for c in cells:
        by_seed = c.details.get("rates_by_seed")
        if not by_seed:
            continue
        k = str(c.top_k[0])
        for split, by_k in by_seed.items():
            v = np.asarray(by_k[k])
            each = ", ".join(f"{seed}: {x:.2f}" for seed, x in zip(c.details["seeds"], v))
            lines.append(f"{c.model} | {c.dataset} {split} | {c.prompt} top-{k}: mean {v.mean():.3f}, sd "
                         f"{v.std(ddof=1):.3f}, {v.min():.2f}-{v.max():.2f} (seed {each})")
    return lines


def run(args: argparse.Namespace) -> int:
    prompts = [canonical_prompt_kind(p, PROMPTS) for p in args.prompt.split(",") if p.strip()]
    if not prompts:
        raise UsageError(f"--prompt {args.prompt!r}: choose from {', '.join(PROMPTS)}")
    top_k = _parse_ints(args.top_k, "--top-k")
    seeds = parse_seeds(args.seed)
    if args.mask_iou_threshold is not None and not 0.0 <= args.mask_iou_threshold <= 1.0:
        raise UsageError(f"--mask-iou-threshold must be in [0, 1], got {args.mask_iou_threshold}")
    if args.zoom_min_side is not None and args.zoom is None:
        raise UsageError("--zoom-min-side applies to the object zoom: give --zoom K with it")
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
        if args.zoom_min_side is not None:
            kwargs["zoom_min_side"] = args.zoom_min_side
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
    label_suffix = (" (TTA)" if args.tta else "") + (
        f" (zoom {args.zoom:g})" if args.zoom is not None else "") + (
        f" (zoom min side {args.zoom_min_side})" if args.zoom_min_side is not None else "") + (
        f" (zoom max side {args.zoom_max_side:g})" if args.zoom_max_side is not None else "")

    def score(spec: str, label: str, data: Any, model_spec: str, det: Any, prompt: str,
              seed: int) -> EvalResult:
        pictures = None
        if args.pictures is not None:
            pictures = Path(args.pictures) / _folder_name(model_spec) / _folder_name(label) / prompt
            if len(seeds) > 1 and prompt in SEEDED_PROMPTS:
                pictures = pictures / f"seed_{seed}"
        try:
            r = evaluate(
                det,
                data,
                prompt=prompt,
                seed=seed,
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
        r.model = model_spec + label_suffix
        return r

    results = []  # one per (dataset, model, prompt, seed): what a paired comparison reads
    cells = []  # one per (dataset, model, prompt): the table's rows, averaged over the seeds
    for spec, label, data in datasets:
        for model_spec, det in detectors:
            for prompt in prompts:
                runs = [score(spec, label, data, model_spec, det, prompt, seed)
                        for seed in (seeds if prompt in SEEDED_PROMPTS else seeds[:1])]
                results.extend(runs)
                cells.append(mean_over_seeds(runs) if len(runs) > 1 else runs[0])
    print(format_table(cells))
    if len(top_k) > 1:
        for k in top_k[1:]:
            print(f"top-{k}:")
            print(format_table(cells, k=k))
    if len(seeds) > 1:
        print(f"prompt seeds {_seed_text(seeds)}: the rates above are means over the draws "
              f"({', '.join(SEEDED_PROMPTS)}); box and text prompts do not depend on the seed")
        for line in _seed_lines(cells):
            print(line)
    first = cells[0].to_dict()
    report = {
        "base": first["base"],
        "new": first["new"],
        "h": first["h"],
        "model": first["model"],
        "dataset": first["dataset"],
        "prompt": first["prompt"],
        "seed": seeds[0] if len(seeds) == 1 else seeds,
        "top_k": first["top_k"],
        "results": [r.to_dict() for r in results],
    }
    if len(seeds) > 1:
        report["seed_means"] = [c.to_dict() for c in cells]
    write_json(report, args.json)
    return 0
