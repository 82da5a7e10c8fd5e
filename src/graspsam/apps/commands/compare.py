"""graspsam compare: is model B better than model A on the same test items? (exact paired test)

Each side is one model's JSON report, or several reports pooled (one sim eval report per scenario
seed, comma-separated): graspsam eval --json results or graspsam sim eval --json reports. The items
are paired by sample (dataset, prompt, prompt seed, split, index) or by sim eval attempt (scenario
seed, scene, target); two reports that do not cover the same items are refused. A report of
graspsam eval --seed 0-9 holds one result per seed: its items are every sample under every draw.
The p-value is taken over the samples, not the items: a sample's draws and prompts are not
independent, so a sample counts once, for the model that passed more of its items (the exact sign
test, which is McNemar's test when each sample is scored once).

    graspsam compare runs/a/eval.json runs/b/eval.json --by split
    graspsam compare a_seed0.json,a_seed1.json b_seed0.json,b_seed1.json
"""

from __future__ import annotations

import argparse

from graspsam.apps.commands.common import UsageError
from graspsam.evaluation.paired import compare_reports
from graspsam.utils.io import write_json

HELP = ("paired comparison of two models' eval / sim eval reports on the same items (exact McNemar / "
        "sign test over samples)")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "compare", help=HELP, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("a", metavar="A.json[,A2.json...]", help="model A's report(s)")
    p.add_argument("b", metavar="B.json[,B2.json...]", help="model B's report(s)")
    p.add_argument("--by", choices=("dataset", "split"), default=None,
                   help="also compare per dataset (and prompt) or per Base / New split; sim eval reports "
                   "per scenario seed")
    p.add_argument("--json", default=None, metavar="OUT", help="write the comparison as JSON ('-' = stdout)")
    p.set_defaults(func=run)


def _load(arg: str) -> list[dict]:
    import json
    from pathlib import Path


    reports = []
    for name in (s.strip() for s in arg.split(",")):
        if not name:
            continue
        path = Path(name)
        if not path.is_file():
            raise UsageError(f"{name}: no such report file")
        try:
            reports.append(json.loads(path.read_text()))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise UsageError(f"{name}: not a JSON report ({exc})") from None
        if not isinstance(reports[-1], dict):
            raise UsageError(f"{name}: a report is a JSON object, got {type(reports[-1]).__name__}")
    if not reports:
        raise UsageError(f"no report file in {arg!r}")
    return reports


def run(args: argparse.Namespace) -> int:
    import sys


    a, b = _load(args.a), _load(args.b)
    try:
        result = compare_reports(a, b, by=args.by)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    out = sys.stderr if args.json == "-" else sys.stdout
    width = max(len(name) for name in result)
    print(f"A: {args.a}\nB: {args.b}", file=out)
    for name, c in result.items():
        print(f"{name.ljust(width)}  {c}", file=out)
    if args.json:
        write_json({"a": args.a, "b": args.b, "by": args.by,
                    "comparisons": {name: c.to_dict() for name, c in result.items()}}, args.json)
    return 0
