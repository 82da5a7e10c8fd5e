"""graspsam weights list|download|path: the weight files graspsam uses, and where they are.

* list: the official SAM checkpoints (URL, size, SHA-256 pin, whether the cache holds them) and the
  models shipped inside the package.
* download NAME [NAME ...] (or --all): fetch official checkpoints into the cache
  (graspsam.modeling.weights: a temporary name, checked against the registered size and SHA-256
  before it is moved into place). A file the cache already holds is checked again, not fetched.
* path NAME: print the cached file's path. It exits 1, saying where to put the file, when the cache
  does not hold it.

The cache is $GRASPSAM_HOME/checkpoints, or torch hub's checkpoints folder. With GRASPSAM_OFFLINE=1
nothing is fetched. On a machine without internet access, download the URL elsewhere and put the
file at the path that list shows.

    graspsam weights list
    graspsam weights download mobile_sam
    graspsam train configs/graspsam_paper.yaml model.sam_checkpoint=$(graspsam weights path mobile_sam)
"""

from __future__ import annotations

import argparse
from typing import Any

from graspsam.apps.commands.common import UsageError, add_deprecated_alias
from graspsam.utils.io import write_json

HELP = "list, download and locate weight files (official SAM checkpoints, bundled models)"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "weights", help=HELP, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    listing = actions.add_parser("list", help="the weight files and whether they are here")
    listing.add_argument("--json", default=None, metavar="OUT",
                         help="also write the list as JSON ('-' = stdout)")
    listing.set_defaults(func=run_list)
    fetch = actions.add_parser("download", help="fetch official checkpoints into the cache, verified")
    fetch.add_argument("names", nargs="*", metavar="NAME",
                       help="backbone names (see: graspsam weights list)")
    fetch.add_argument("--all", action="store_true", help="every official checkpoint")
    quiet = fetch.add_argument("--quiet", action="store_true", help="no progress bar")
    add_deprecated_alias(fetch, "--no-progress", quiet)
    fetch.set_defaults(func=run_download)
    path = actions.add_parser("path", help="print the path of a cached or bundled weight file")
    path.add_argument("name", metavar="NAME")
    path.set_defaults(func=run_path)


def official_files() -> list[dict[str, Any]]:
    """One row per registered backbone with an official checkpoint."""
    from graspsam.modeling.backbones import BACKBONES
    from graspsam.modeling.weights import cache_dir

    rows = []
    for spec in BACKBONES.values():
        if spec.url is None or spec.filename is None:
            continue
        path = cache_dir() / spec.filename
        rows.append({
            "name": spec.name, "kind": "official SAM checkpoint", "file": spec.filename, "url": spec.url,
            "size": spec.size, "sha256": spec.sha256, "path": str(path), "present": path.is_file(),
        })
    return rows


def bundled_files() -> list[dict[str, Any]]:
    """The models shipped inside the package (GraspSAM and the grasp-outcome reranker)."""
    from graspsam.modeling.grasp_outcome import DEFAULT_OUTCOME_MODEL, bundled_outcome_path
    from graspsam.modeling.registry import bundled_model_path, list_models

    rows = []
    for name in list_models():
        path = bundled_model_path(name)
        if path is None:  # a registered configuration (random weights), not a file
            continue
        files = [path] if path.is_file() else sorted(p for p in path.iterdir() if p.is_file())
        rows.append({"name": name, "kind": "bundled GraspSAM", "path": str(path), "present": True,
                     "size": sum(f.stat().st_size for f in files)})
    outcome = bundled_outcome_path(DEFAULT_OUTCOME_MODEL)
    if outcome.is_file():
        rows.append({"name": DEFAULT_OUTCOME_MODEL, "kind": "bundled grasp-outcome model",
                     "path": str(outcome), "present": True, "size": outcome.stat().st_size})
    return rows


def _mb(size: int | None) -> str:
    return "?" if size is None else f"{size / 1e6:.1f} MB"


def run_list(args: argparse.Namespace) -> int:
    from graspsam.modeling.weights import cache_dir

    official, bundled = official_files(), bundled_files()
    print(f"official SAM checkpoints (cache: {cache_dir()}; set GRASPSAM_HOME to change):")
    for r in official:
        state = "cached" if r["present"] else "not cached"
        print(f"  {r['name']:<22} {r['file']:<26} {_mb(r['size']):>9}  {state:<10}  {r['url']}")
    print("bundled with the package:")
    for r in bundled:
        print(f"  {r['name']:<22} {r['kind']:<26} {_mb(r['size']):>9}  {r['path']}")
    if args.json:
        write_json({"cache": str(cache_dir()), "official": official, "bundled": bundled}, args.json)
    return 0


def run_download(args: argparse.Namespace) -> int:
    import sys

    from graspsam.modeling.backbones import checkpoint_path
    from graspsam.modeling.weights import CheckpointError

    known = {r["name"]: r for r in official_files()}
    if args.all == bool(args.names):
        raise UsageError("name the checkpoints to download, or pass --all")
    names = list(known) if args.all else args.names
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UsageError(f"no official checkpoint for {unknown}; choose from {sorted(known)}")
    failed = 0
    for name in names:
        try:
            path = checkpoint_path(name, progress=not args.quiet)
        except CheckpointError as exc:
            print(f"{name}: {exc}", file=sys.stderr)
            failed += 1
            continue
        print(f"{name}: {path} (size and SHA-256 checked)")
    return 1 if failed else 0


def run_path(args: argparse.Namespace) -> int:
    import sys


    rows = {r["name"]: r for r in [*official_files(), *bundled_files()]}
    if args.name not in rows:
        raise UsageError(f"unknown weight file {args.name!r}; choose from {sorted(rows)}")
    row = rows[args.name]
    if not row["present"]:
        print(f"{args.name}: {row['file']} is not in the cache; download it with 'graspsam weights download "
              f"{args.name}', or fetch {row['url']} elsewhere and put it at {row['path']}", file=sys.stderr)
        return 1
    print(row["path"])
    return 0
