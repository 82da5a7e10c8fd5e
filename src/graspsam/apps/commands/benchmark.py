"""graspsam benchmark: encoder / decoder-per-prompt / post-processing / end-to-end milliseconds.

Random weights (timing does not depend on them), a 1024 x 1024 image, 10-point prompts, 1 and 10
prompts on one image, float32 and (where the CPU has bfloat16 units) bfloat16 autocast. Only this
machine's figures are printed; for ratios to the official code, measured side by side on the same
machine, run: python benchmarks/official_side_by_side.py --official DIR
"""

from __future__ import annotations

import argparse

from graspsam.apps.commands.common import UsageError
from graspsam.utils.io import write_json

HELP = "time encoder, decoder per prompt, post-processing and end to end (1 and 10 prompts)"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "benchmark", help=HELP, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--backbone",
        action="append",
        default=None,
        help="mobile_sam, efficient_sam_vitt, efficient_sam_vits or tiny (repeatable; "
        "default mobile_sam and efficient_sam_vitt)",
    )
    p.add_argument("--adapter", default="rein", choices=("rein", "lora", "none"))
    p.add_argument(
        "--precision",
        action="append",
        choices=("float32", "bfloat16", "int8"),
        default=None,
        help="repeatable; default float32, and bfloat16 where the CPU has bfloat16 units (int8: the "
        "image encoder's linear layers quantised, CPU only, compared with float32)",
    )
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    p.add_argument("--image-size", type=int, default=1024, help="side of the square test image")
    p.add_argument("--prompts", type=int, default=10, help="prompts in the batched case (default 10)")
    p.add_argument("--points", type=int, default=10, help="points per prompt (default 10)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=None, metavar="OUT", help="write the report here ('-' = stdout)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import sys

    from graspsam.inference.benchmark import run_benchmark

    if min(args.threads, args.image_size, args.prompts, args.points, args.repeats) < 1 or args.warmup < 0:
        raise UsageError("--threads, --image-size, --prompts, --points and --repeats must be >= 1")
    backbones = args.backbone or ["mobile_sam", "efficient_sam_vitt"]
    log = (lambda s: print(s, file=sys.stderr)) if args.json == "-" else print
    try:
        report = run_benchmark(
            backbones,
            adapter=args.adapter,
            precisions=tuple(args.precision) if args.precision else None,
            threads=args.threads,
            image_size=args.image_size,
            many=args.prompts,
            points_per_prompt=args.points,
            repeats=args.repeats,
            warmup=args.warmup,
            device=args.device,
            log=log,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    for name, entry in report["results"].items():
        if "bfloat16_vs_float32" in entry:
            log(f"{name} bfloat16 vs float32: {entry['bfloat16_vs_float32']}")
    write_json(report, args.json)
    return 0
