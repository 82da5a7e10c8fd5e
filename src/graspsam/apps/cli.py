"""The ``graspsam`` console script: a thin layer over the Python API."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from graspsam import __version__
from graspsam.apps.commands import COMMAND_MODULES
from graspsam.apps.commands.common import UsageError, load_model_for_command

__all__ = ["UsageError", "build_parser", "load_model_for_command", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="graspsam",
        description="Prompt-driven robotic grasp detection with Segment Anything (GraspSAM).",
    )
    parser.add_argument("--version", action="version", version=f"graspsam {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"graspsam.apps.commands.{name}").register(subparsers)
    _name_commands(parser)
    return parser


def _name_commands(parser: argparse.ArgumentParser) -> None:
    """Give every (sub)command's namespace its full name ("graspsam sim eval"), for error messages:
    the deepest parser's default wins."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                sub.set_defaults(command_prog=sub.prog)
                _name_commands(sub)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        # argparse gives the key=value overrides of ``train CONFIG --data X key=value`` no place once
        # an option came between them and the config: they are overrides all the same.
        if getattr(args, "takes_overrides", False) and all("=" in e and not e.startswith("-") for e in extra):
            args.overrides = [*args.overrides, *extra]
        else:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"{getattr(args, 'command_prog', 'graspsam')}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
