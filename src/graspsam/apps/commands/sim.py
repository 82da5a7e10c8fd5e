"""graspsam sim generate (datasets by simulated grasp trials) and graspsam sim eval (physical
evaluation of a grasp detector in Bullet).

    graspsam sim generate --out DIR --kind single|clutter --scenes N --seed S [--workers W] [--shard i/N]
    graspsam sim annotate MANIFEST --kind single|clutter --scenes N --seed S   (physics only)
    graspsam sim render MANIFEST --out DIR [--image-size N] [--appearance CONFIG] [--seed S]
    graspsam sim eval --model NAME|CHECKPOINT --scenes N --seed S --json OUT
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from graspsam.apps.commands.common import (
    UsageError,
    add_deprecated_alias,
    add_out_argument,
    deprecated_command,
    prompt_kind_type,
    resolve_out,
)
from graspsam.sim.appearance import load_appearance
from graspsam.sim.evaluate import SimEvalConfig, print_progress, sim_eval
from graspsam.utils.io import write_json

# The prompt kinds (graspsam.structures.prompts.PROMPT_KINDS) sim eval makes from a target's mask.
SIM_PROMPTS = ("1point", "3points", "5points", "10points", "box", "text")


def register(subparsers: argparse._SubParsersAction) -> None:
    sim = subparsers.add_parser("sim", help="simulated grasping world: generate datasets, evaluate detectors",
                                description="Simulated grasping world (Bullet).")
    sim_sub = sim.add_subparsers(dest="sim_command", metavar="SUBCOMMAND")
    gen = sim_sub.add_parser(
        "generate", help="generate a Jacquard- or Grasp-Anything-layout dataset by grasp trials",
        description="Generate scenes, annotate them by simulated grasp trials and write them in the "
        "Jacquard layout (--kind single) or the Grasp-Anything layout (--kind clutter), with the "
        "scenes' manifest (DIR/manifest.jsonl.gz). Resumable: rerun the same command to finish an "
        "interrupted run. The same as 'sim annotate' followed by 'sim render'.",
    )
    add_out_argument(gen, "output folder, the dataset root", metavar="DIR")
    _add_scene_args(gen)
    _add_output_args(gen)
    gen.set_defaults(func=run_generate)

    ann = sim_sub.add_parser(
        "annotate", help="run the physics of a dataset (scenes and grasp trials) into a manifest",
        description="Drop and settle the objects of every scene and try every candidate grasp with the "
        "simulated gripper; write the result, with no image, to MANIFEST (gzip JSON Lines, see "
        "graspsam.sim.manifest). Resumable and extendable: scenes already in MANIFEST are kept, and "
        "a larger --scenes adds the scenes beyond. 'sim render' draws the dataset from it.",
    )
    ann.add_argument("manifest", metavar="MANIFEST", help="the manifest file to write (.jsonl.gz)")
    _add_scene_args(ann)
    _add_output_args(ann)
    ann.set_defaults(func=run_annotate)

    ren = sim_sub.add_parser(
        "render", help="draw a dataset from a manifest, with no physics",
        description="Rebuild every scene of MANIFEST at its settled poses and write RGB, depth, masks, "
        "camera files and the trials' grasps in the Jacquard or Grasp-Anything layout. The files "
        "depend only on the manifest and the options: rendering twice gives the same bytes.",
    )
    ren.add_argument("manifest", metavar="MANIFEST",
                     help="a manifest written by 'sim annotate' or 'sim generate'")
    add_out_argument(ren, "output folder, the dataset root", metavar="DIR")
    ren.add_argument("--image-size", type=int, default=None,
                     help="square image size in pixels (default: the annotated size)")
    ren.add_argument("--appearance", metavar="CONFIG", default=None,
                     help="appearance randomisation: a YAML file or a preset name "
                     "(plain, randomized); default plain (the annotated look)")
    ren.add_argument("--seed", type=int, default=0, help="seed of the appearance randomisation (default 0)")
    ren.add_argument("--scenes", type=int, default=None, metavar="N",
                     help="render only the first N scenes (indices 0..N-1; default all)")
    ren.add_argument("--workers", type=int, default=1, help="parallel processes on this machine")
    ren.add_argument("--overwrite", action="store_true",
                     help="replace an earlier render in --out (a folder 'sim render' wrote; never another)")
    _add_output_args(ren)
    ren.set_defaults(func=run_render)

    ev = sim_sub.add_parser("eval", help=EVAL_HELP, description=EVAL_DESCRIPTION)
    _add_eval_args(ev)
    ev.set_defaults(func=run_eval)
    sim.set_defaults(func=lambda args: (sim.print_help(), 2)[1])
    # The spelling of earlier releases, kept for one release: a hidden command with the same options.
    old = subparsers.add_parser("sim-eval", description=EVAL_DESCRIPTION)
    _add_eval_args(old)
    old.set_defaults(func=deprecated_command(run_eval, "sim-eval", "sim eval"))


EVAL_HELP = "evaluate a grasp detector by simulated grasps (the paper's robot protocol)"
EVAL_DESCRIPTION = (
    "The paper's robot protocol in Bullet: 6 cluttered objects from a 20-object set, a prompted "
    "target, the detector's top grasp executed and lifted 20 cm; wrong object = failure."
)


def _add_eval_args(ev: argparse.ArgumentParser) -> None:
    model = ev.add_argument("--model", default=None, metavar="NAME|CHECKPOINT",
                            help="a registered detector (e.g. oracle), a registered model "
                                 "(e.g. graspsam_default) or a checkpoint path (required)")
    add_deprecated_alias(ev, "--predictor", model)
    model_arg = ev.add_argument("--model-arg", action="append", default=[], metavar="KEY=VALUE",
                                help="keyword argument for the detector factory, repeatable "
                                "(e.g. model=graspsam_tiny_rein, device=cpu)")
    add_deprecated_alias(ev, "--predictor-arg", model_arg)
    ev.add_argument("--scenes", type=int, default=100, help="scenarios (default 100 = 5 per object)")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--prompt", type=prompt_kind_type(SIM_PROMPTS), choices=SIM_PROMPTS, default="10points",
                    help="prompt made from the target (default 10points: 10 random clicks)")
    ev.add_argument("--image-size", type=int, default=512)
    ev.add_argument("--opening-margin", type=float, default=0.0, metavar="M",
                    help="metres added to every predicted opening before execution, a robot's pre-grasp "
                    "clearance (default 0: as predicted)")
    ev.add_argument("--pictures", metavar="DIR", default=None,
                    help="folder for one picture per attempt (default: <json dir>/sim_eval_pictures when "
                    "--json is a file)")
    ev.add_argument("--quiet", action="store_true", help="no progress lines")
    ev.add_argument("--json", metavar="OUT", default=None, help="write the report as JSON ('-' = stdout)")


def _add_scene_args(parser: argparse.ArgumentParser) -> None:
    """The settings that decide the scenes and their trials (shared by generate and annotate)."""
    parser.add_argument("--kind", choices=("single", "clutter"), default="single")
    parser.add_argument("--scenes", type=int, default=10, help="number of scenes (default 10)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1, help="parallel processes on this machine")
    parser.add_argument("--image-size", type=int, default=None,
                        help="square image size in pixels (default 1024 single, 416 clutter)")
    parser.add_argument("--objects", choices=("random_urdfs", "everyday", "all", "tools"),
                        default="random_urdfs",
                        help="object set: the procedural blobs, the everyday models, both, or the "
                             "procedural tools (default random_urdfs)")
    parser.add_argument("--split", choices=("base", "new", "all"), default="base",
                        help="Base (training) objects, New (held-out) objects, or both (default base)")
    parser.add_argument("--candidates", type=int, default=None,
                        help="grasp candidates tried per object (default 32 single, 12 clutter)")
    parser.add_argument("--no-randomize", action="store_true",
                        help="fixed top-down camera, light and table instead of randomised ones")
    parser.add_argument("--shard", default="0/1", metavar="i/N",
                        help="take scenes with index %% N == i (0-based), for job arrays (default 0/1)")


def _add_output_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument("--json", metavar="OUT", default=None,
                        help="write the run summary as JSON ('-' = stdout)")


def _generate_config(args: argparse.Namespace) -> Any:
    from graspsam.sim.generate import GenerateConfig, parse_shard

    return GenerateConfig(
        kind=args.kind, scenes=args.scenes, seed=args.seed, image_size=args.image_size,
        objects=args.objects, split=args.split, candidates_per_object=args.candidates,
        randomize_appearance=not args.no_randomize, workers=args.workers, shard=parse_shard(args.shard),
    )


def run_annotate(args: argparse.Namespace) -> int:
    from graspsam.sim.generate import annotate, print_progress
    from graspsam.sim.manifest import ManifestError

    try:
        config = _generate_config(args)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    try:
        summary = annotate(args.manifest, config, progress=None if args.quiet else print_progress)
    except (ManifestError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from exc
    if args.json is not None:
        write_json(summary, args.json)
    if args.json != "-":
        state = "complete" if summary["complete"] else "incomplete"
        print(f"{summary['scenes']} scenes ({state}) in {summary['manifest']}: {summary['positives']} "
              f"positive grasps of {summary['trials']} trials, {summary['bytes']} bytes")
    return 0


def run_render(args: argparse.Namespace) -> int:
    from graspsam.sim.render import RenderConfig, render_dataset

    def progress(k: int, n: int) -> None:
        if k == n or k % 50 == 0:
            print(f"[{k}/{n}] scenes rendered", file=sys.stderr)

    from graspsam.sim.manifest import ManifestError
    from graspsam.sim.render import RenderError

    try:
        config = RenderConfig(image_size=args.image_size, seed=args.seed, scenes=args.scenes,
                              workers=args.workers, appearance=load_appearance(args.appearance))
    except (ValueError, FileNotFoundError) as exc:
        raise UsageError(f"--appearance / options: {exc}") from exc
    out = resolve_out(args)
    try:
        summary = render_dataset(args.manifest, out, config, progress=None if args.quiet else progress,
                                 overwrite=args.overwrite)
    except (ManifestError, RenderError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from exc
    if args.json is not None:
        write_json(summary, args.json)
    if args.json != "-":
        print(f"{summary['scenes']} scenes rendered into {summary['out']}: {summary['samples']} samples "
              f"({summary['base']} base, {summary['new']} new) in {summary['seconds']:.1f} s")
    return 0


def run_generate(args: argparse.Namespace) -> int:
    from graspsam.sim.generate import generate, print_progress

    out = resolve_out(args)
    try:
        summary = generate(out, _generate_config(args), progress=None if args.quiet else print_progress)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    if args.json is not None:
        write_json(summary, args.json)
    if args.json != "-":
        print(f"{summary['scenes_done']} scenes in {summary['out']}: {summary['samples']} samples "
              f"({summary['base']} base, {summary['new']} new), {summary['positives']} positive grasps of "
              f"{summary['trials']} trials")
    return 0


def _model_kwargs(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings -> kwargs; values that parse as JSON (numbers, true/false) are converted."""
    import json

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--model-arg must be KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def run_eval(args: argparse.Namespace) -> int:
    from graspsam.inference.detector_registry import build_detector

    if args.model is None:
        raise UsageError("the detector is required: --model NAME|CHECKPOINT")
    try:
        config = SimEvalConfig(scenes=args.scenes, seed=args.seed, prompt=args.prompt,
                               image_size=args.image_size, opening_margin=args.opening_margin)
        detector: Any = build_detector(args.model, **_model_kwargs(args.model_arg))
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    pictures = args.pictures
    if pictures is None and args.json not in (None, "-"):
        pictures = Path(args.json).parent / "sim_eval_pictures"
    report = sim_eval(detector, config, pictures=pictures, progress=None if args.quiet else print_progress)
    write_json(report, args.json)
    b, n = report["base"], report["new"]

    def pct(x: float | None) -> str:
        return "n/a" if x is None else f"{100 * x:.1f}%"

    lo_hi = report["interval_95"]
    interval = "" if lo_hi is None else f" [95% CI {pct(lo_hi[0])}-{pct(lo_hi[1])}]"
    print(f"sim eval {report['predictor']}: {report['successes']}/{report['attempts']} = "
          f"{pct(report['success_rate'])}{interval} (base {pct(b['success_rate'])}, new "
          f"{pct(n['success_rate'])})", file=sys.stderr)
    if report["failure_modes"]:
        by_count = sorted(report["failure_modes"].items(), key=lambda kv: -kv[1])
        modes = ", ".join(f"{k} {v}" for k, v in by_count)
        print(f"  failures: {modes}", file=sys.stderr)
    return 0
