"""graspsam info [--json OUT]: version, registered backbones and their parameter counts.

The counts are measured on the built models (on the meta device, so no memory is allocated and the
command takes about a second), never copied from a table.

The report is assembled by build_report(args) from independent sections (SECTIONS); a later option
(e.g. --model NAME) adds its own section function to the list and its own argument in register.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

from graspsam.apps.commands.common import UsageError
from graspsam.utils.io import write_json

COMPONENTS = ("image_encoder", "prompt_encoder", "mask_decoder")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "info", help="show the version and the registered backbones", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument(
        "--json",
        metavar="OUT",
        default=None,
        help="also write the report as JSON to OUT ('-' = standard output)",
    )
    parser.add_argument(
        "--model",
        metavar="NAME",
        default=None,
        help="also show one GraspSAM configuration in detail: parameters, MACs and "
        "FLOPs beside the paper's figures",
    )
    parser.set_defaults(func=run)


def count_params(module: Any) -> int:
    return sum(p.numel() for p in module.parameters())


def backbone_info(name: str) -> dict[str, Any]:
    """Build backbone ``name`` on the meta device and count its parameters per component."""
    import torch

    from graspsam.modeling.backbones import build_sam, get_backbone
    from graspsam.modeling.weights import OPTIONAL_KEYS, cache_dir

    spec = get_backbone(name)
    with torch.device("meta"):
        sam = build_sam(name)
    params = {c: count_params(getattr(sam, c)) for c in COMPONENTS}
    params["total"] = sum(params.values())
    # Parameters the forward pass never uses (TinyViT's classifier), so "in use" can be reported too.
    unused_prefixes = OPTIONAL_KEYS.get(spec.family, ())
    unused = sum(
        p.numel() for k, p in sam.named_parameters() if unused_prefixes and k.startswith(unused_prefixes)
    )
    entry: dict[str, Any] = {
        "name": name,
        "family": spec.family,
        "description": spec.description,
        "img_size": sam.img_size,
        "interm_dim": sam.image_encoder.interm_dim,
        "params": params,
        "params_unused": unused,
        "params_in_use": params["total"] - unused,
        "checkpoint": None,
    }
    if spec.filename:
        path = cache_dir() / spec.filename
        entry["checkpoint"] = {
            "file": spec.filename,
            "url": spec.url,
            "size": spec.size,
            "sha256": spec.sha256,
            "container": spec.container,
            "cache_path": str(path),
            "cached": path.is_file(),
        }
    return entry


def backbones_section(args: argparse.Namespace) -> dict[str, Any]:
    from graspsam.modeling.backbones import list_backbones

    return {"backbones": [backbone_info(n) for n in list_backbones()]}


def version_section(args: argparse.Namespace) -> dict[str, Any]:
    import platform

    import torch

    from graspsam import __version__

    return {"version": __version__, "python": platform.python_version(), "torch": torch.__version__}


def models_section(args: argparse.Namespace) -> dict[str, Any]:
    """Every registered GraspSAM configuration, counted on the meta device; ``--model`` adds one in detail."""
    from graspsam.modeling.complexity import model_report, models_summary
    from graspsam.modeling.registry import list_graspsam_models

    section: dict[str, Any] = {"models": models_summary()}
    name = getattr(args, "model", None)
    if name is not None:
        if name not in list_graspsam_models():

            raise UsageError(f"unknown --model {name!r}; choose from: {', '.join(list_graspsam_models())}")
        section["model"] = model_report(name)
    return section


SECTIONS: list[Callable[[argparse.Namespace], dict[str, Any]]] = [
    version_section,
    backbones_section,
    models_section,
]


def build_report(args: argparse.Namespace) -> dict[str, Any]:
    report: dict[str, Any] = {}
    for section in SECTIONS:
        report.update(section(args))
    return report


def format_text(report: dict[str, Any]) -> str:
    lines = [
        f"graspsam {report['version']} (python {report['python']}, torch {report['torch']})",
        "",
        "backbones (parameters measured on the built model):",
    ]
    lines.append(
        f"  {'name':<20} {'image_encoder':>14} {'prompt_encoder':>15} {'mask_decoder':>13} {'total':>12}"
        "  checkpoint"
    )
    notes = []
    for b in report.get("backbones", []):
        p = b["params"]
        ck = b["checkpoint"]
        ck_text = "-" if ck is None else f"{ck['file']} ({'cached' if ck['cached'] else 'not cached'})"
        lines.append(
            f"  {b['name']:<20} {p['image_encoder']:>14,} {p['prompt_encoder']:>15,} "
            f"{p['mask_decoder']:>13,} {p['total']:>12,}  {ck_text}"
        )
        if b["params_unused"]:
            notes.append(
                f"  {b['name']}: total includes {b['params_unused']:,} unused parameters "
                f"(TinyViT classifier head); {b['params_in_use']:,} in use"
            )
    lines += notes
    if report.get("backbones"):
        from graspsam.modeling.weights import cache_dir

        lines.append(f"  checkpoint cache: {cache_dir()} (set GRASPSAM_HOME to change)")
    if report.get("models"):
        lines += [
            "",
            "GraspSAM models (meta device; MACs for 1 image + one 10-point prompt):",
            f"  {'name':<36} {'params':>12} {'trainable':>11} {'GMACs':>9}",
        ]
        lines += [
            f"  {m['name']:<36} {m['params_total']:>12,} {m['params_trainable']:>11,} {m['macs'] / 1e9:>9.2f}"
            for m in report["models"]
        ]
    if report.get("model"):
        from graspsam.modeling.complexity import format_model_report

        lines += ["", format_model_report(report["model"])]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:

    report = build_report(args)
    if args.json != "-":
        print(format_text(report))
    write_json(report, args.json)
    return 0
