"""``graspsam data check ROOT --format F [--json OUT]``: validate a dataset folder without training."""

from __future__ import annotations

import argparse
import sys

from graspsam.apps.commands.common import UsageError
from graspsam.data.errors import DatasetError
from graspsam.utils.io import write_json

FORMATS = ("jacquard", "grasp-anything", "grasp-anything-pp", "cornell", "ocid")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("data", help="dataset tools (check a dataset folder)")
    sub = parser.add_subparsers(dest="data_command", metavar="ACTION")
    check = sub.add_parser(
        "check",
        help="validate a dataset folder: files, grasps parsed/skipped, mask area, valid depth",
        description="Read every sample of a dataset folder and report what was found, per sample and in "
        "total. Exit code 1 if any sample has an error.",
    )
    check.add_argument("root", help="dataset folder")
    check.add_argument("--format", required=True, choices=FORMATS, help="dataset format")
    check.add_argument("--json", metavar="OUT", help="write the report as JSON ('-' = stdout)")
    check.add_argument("--limit", type=int, help="check only the first N samples (sorted)")
    check.add_argument(
        "--image-dir", help="Grasp-Anything++: folder of the base-set images (default ROOT/image)"
    )
    check.add_argument("--quiet", action="store_true", help="print only the summary")
    check.set_defaults(func=run)
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])


def run(args: argparse.Namespace) -> int:
    from graspsam.data.check import check_dataset

    if args.limit is not None and args.limit < 1:
        raise UsageError(f"--limit must be >= 1, got {args.limit}")
    kwargs = {}
    if args.image_dir:
        if args.format != "grasp-anything-pp":
            raise UsageError("--image-dir only applies to --format grasp-anything-pp")
        kwargs["image_dir"] = args.image_dir
    try:
        report = check_dataset(args.format, args.root, limit=args.limit, **kwargs)
    except DatasetError as exc:
        raise UsageError(str(exc)) from exc
    # Human-readable lines go to stderr when the JSON goes to stdout, so '--json -' stays parseable.
    out = sys.stderr if args.json == "-" else sys.stdout
    if not args.quiet:
        for s in report["samples"]:
            if not s["ok"]:
                print(f"ERROR {s['id']}: {s['error']}", file=out)
                continue
            depth = ", ".join(f"{k} {v:.1%} valid" for k, v in s.get("valid_depth", {}).items())
            skipped = f" skipped {s['skipped']} {s['skip_reasons']}" if s["skipped"] else ""
            warn = f" WARNING: {'; '.join(s['warnings'])}" if s["warnings"] else ""
            print(
                f"{s['id']}: {s['image_size'][0]}x{s['image_size'][1]}, {s['grasps']} grasps{skipped}, "
                f"mask {s['mask_area']} px{', ' + depth if depth else ''}{warn}",
                file=out,
            )
    sm = report["summary"]
    print(
        f"{sm['format']} at {sm['root']}: {sm['samples_checked']} samples checked "
        f"({sm['samples_found']} found), "
        f"{sm['ok']} ok, {sm['errors']} with errors; {sm['grasps']} grasps, {sm['skipped']} rectangles "
        f"skipped {sm['skip_reasons'] or ''}".rstrip(),
        file=out,
    )
    if "split_counts" in sm:
        c = sm["split_counts"]
        print(f"split lists: {c['base']} base, {c['new']} new, {c['unlisted']} unlisted", file=out)
    write_json(report, args.json)
    return 1 if sm["errors"] else 0
