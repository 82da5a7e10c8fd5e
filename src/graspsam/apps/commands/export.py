"""graspsam export MODEL --out DIR: the model as ONNX graphs for onnxruntime, TensorRT and friends.

Writes encoder.onnx (once per image), decoder.onnx (prompts -> mask and grasp maps) and the manifest
graspsam_onnx.json (graspsam.export). Both graphs are checked against the PyTorch model in
onnxruntime on seeded random inputs; the largest difference is printed, and above --atol the export
fails. The folder is a model like any other:

    graspsam export graspsam_default --out export/graspsam_default
    graspsam predict scene.png --point 120,140 --model export/graspsam_default
    graspsam eval --model export/graspsam_default --data configs/default_model/eval.yaml

Needs the export extra: pip install "graspsam[export]".
"""

from __future__ import annotations

import argparse

from graspsam.apps.commands.common import UsageError, load_model_for_command
from graspsam.utils.io import write_json

HELP = "export a model as ONNX (image encoder + prompt/grasp decoder), checked against PyTorch"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export", help=HELP, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("model", help="a checkpoint path, a bundled model (graspsam_default) or a registered name")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write the graphs and manifest to")
    p.add_argument("--format", choices=("onnx",), default="onnx", help="export format (default: onnx)")
    p.add_argument("--opset", type=int, default=None, help="ONNX opset (default: torch.onnx's)")
    p.add_argument("--atol", type=float, default=None,
                   help="largest |ONNX - PyTorch| accepted on the check inputs (default: 1e-4)")
    p.add_argument("--no-verify", action="store_true",
                   help="skip the onnxruntime check (the manifest then records no difference)")
    p.add_argument("--sam-checkpoint", default=None,
                   help="the SAM weights a trainable-only checkpoint was trained on")
    p.add_argument("--json", default=None, metavar="OUT",
                   help="also write the manifest to OUT ('-' = stdout)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from graspsam.export.onnx import DEFAULT_ATOL, ExportError, export_onnx, is_onnx_export

    if is_onnx_export(args.model):
        raise UsageError(f"{args.model} is already an ONNX export")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a folder")
    model = load_model_for_command(args.model, sam_checkpoint=args.sam_checkpoint)
    try:
        manifest = export_onnx(
            model, out, opset=args.opset, verify=not args.no_verify,
            atol=DEFAULT_ATOL if args.atol is None else args.atol, source=str(args.model),
        )
    except ImportError as exc:
        raise UsageError(str(exc)) from None
    except ExportError as exc:
        print(f"graspsam export: {exc}", file=sys.stderr)
        return 1
    sizes = ", ".join(f"{e['path']} {e['bytes'] / 1e6:.1f} MB" for e in manifest["files"].values())
    print(f"wrote {out}: {sizes}, opset {manifest['opset']}")
    verified = manifest["verified"]
    if verified is None:
        print("not verified (--no-verify)")
    else:
        diffs = verified["max_abs_diff"]
        worst = max(diffs, key=diffs.get)
        print(f"onnxruntime vs PyTorch: largest |difference| {diffs[worst]:.2e} ({worst}), "
              f"atol {verified['atol']:g}")
    write_json(manifest, args.json)
    return 0
