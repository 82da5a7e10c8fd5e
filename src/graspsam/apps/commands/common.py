"""What the command modules share: the usage error, model loading, the deprecated spellings and the
prompt-kind options.

This module sits below both the commands and apps/cli.py (which re-exports UsageError), so a command
never imports from the module that imports it.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from graspsam.structures.prompts import prompt_kind


class UsageError(Exception):
    """Raised by a command for bad user input; printed without a traceback, exit code 2."""


def load_model_for_command(spec: Any, **kwargs: Any) -> Any:
    """``graspsam.inference.load_model``, with an unknown name or a bad checkpoint / export folder
    reported as a UsageError (exit 2, the reason) instead of a traceback."""
    from graspsam.inference import load_model
    from graspsam.inference.loading import ModelNotFoundError

    try:
        return load_model(spec, **kwargs)
    except ModelNotFoundError as exc:
        raise UsageError(str(exc)) from None
    except ValueError as exc:  # CheckpointError (an ONNX ExportError too) and friends
        raise UsageError(f"cannot load model {spec!r}: {exc}") from None


# --- deprecated spellings --------------------------------------------------------------------------


def warn_deprecated(old: str, new: str) -> None:
    """Tell the user, on stderr, that ``old`` is an old spelling of ``new``. Printed rather than
    raised through :mod:`warnings`, whose default filters hide DeprecationWarning outside __main__."""
    print(f"graspsam: DeprecationWarning: {old} is deprecated and will be removed in the next release; "
          f"use {new}", file=sys.stderr)


def add_deprecated_alias(parser: argparse.ArgumentParser, old: str, target: argparse.Action) -> None:
    """Accept option ``old`` as a hidden spelling of the option ``target`` (the action
    ``parser.add_argument`` returned): the value lands where ``target`` puts it, with a warning."""
    new = target.option_strings[-1]

    class _Alias(argparse.Action):
        def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                     values: Any, option_string: str | None = None) -> None:
            warn_deprecated(option_string or old, new)
            target(parser, namespace, values, new)

    parser.add_argument(
        old, action=_Alias, dest=target.dest, nargs=target.nargs, type=target.type,
        choices=target.choices, metavar=target.metavar, default=argparse.SUPPRESS, help=argparse.SUPPRESS,
    )


def add_out_argument(parser: argparse.ArgumentParser, help: str, metavar: str = "OUT") -> None:
    """``--out DIR``, with the positional OUT of earlier releases still read (with a warning);
    :func:`resolve_out` gives the folder."""
    parser.add_argument("legacy_out", nargs="?", default=None, metavar=metavar, help=argparse.SUPPRESS)
    parser.add_argument("--out", default=None, metavar=metavar, help=f"{help} (required)")


def resolve_out(args: argparse.Namespace) -> str:
    """The folder of ``--out``, or of the deprecated positional OUT."""
    legacy = getattr(args, "legacy_out", None)
    if legacy is not None:
        if args.out is not None:
            raise UsageError(f"the output folder is given twice ({legacy} and --out {args.out}); "
                             "give it once, as --out")
        warn_deprecated(f"the positional output folder ({legacy})", f"--out {legacy}")
        return legacy
    if args.out is None:
        raise UsageError("the output folder is required: --out DIR")
    return args.out


def deprecated_command(run: Callable[[argparse.Namespace], int], old: str, new: str
                       ) -> Callable[[argparse.Namespace], int]:
    """``run``, announcing first that the command was called by its old name."""

    def run_old(args: argparse.Namespace) -> int:
        warn_deprecated(f"'graspsam {old}'", f"'graspsam {new}'")
        return run(args)

    return run_old


# --- prompt kinds ------------------------------------------------------------------------------------


def canonical_prompt_kind(name: str, allowed: Sequence[str], flag: str = "--prompt") -> str:
    """``name`` as one of ``allowed`` (canonical kinds of ``graspsam.structures.prompts``); an old
    spelling (points10, point1, 10point) is translated by ``prompt_kind`` and its warning printed."""

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DeprecationWarning)
        try:
            kind = prompt_kind(name.strip())
        except ValueError:
            raise UsageError(f"{flag} {name!r}: choose from {', '.join(allowed)}") from None
    for w in caught:
        if issubclass(w.category, DeprecationWarning):
            warn_deprecated(f"{flag} {name}", f"{flag} {kind}")
    if kind not in allowed:
        raise UsageError(f"{flag} {kind!r} does not apply here: choose from {', '.join(allowed)}")
    return kind


def prompt_kind_type(allowed: Iterable[str], flag: str = "--prompt") -> Callable[[str], str]:
    """An argparse ``type`` that reads one prompt kind (old spellings translated, with a warning);
    the choices stay ``allowed``, so ``--help`` lists only canonical kinds."""
    allowed = tuple(allowed)

    def read(text: str) -> str:
        try:
            return canonical_prompt_kind(text, allowed, flag)
        except UsageError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return read
