"""graspsam convert OFFICIAL.pth --out DIR: a checkpoint of the official GraspSAM training code as a
model.

The official train.py checkpoint ({"epoch", "model", "optimizer", "scheduler"}, read with
torch.load(weights_only=True)) is renamed key by key (graspsam.modeling.official) and written as a
GraspSAM model folder, which predict, eval, serve and export then take:

    graspsam convert final_result/.../epoch_54_sr_91.20.pth --out runs/converted
    graspsam predict scene.png --point 412,230 --model runs/converted --postprocess paper

The Rein variants' files hold no frozen backbone: it is rebuilt from the official MobileSAM /
EfficientSAM checkpoint (--sam-checkpoint, default the one in the weights cache), which must be the
one the model was trained from. Keys the converter does not know, or that the model needs and the file
lacks, are named in the error.
"""

from __future__ import annotations

import argparse

from graspsam.apps.commands.common import UsageError, add_out_argument, resolve_out
from graspsam.utils.io import write_json

HELP = "convert a checkpoint of the official GraspSAM training code into a GraspSAM model folder"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "convert", help=HELP, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("checkpoint", metavar="OFFICIAL.pth", help="a checkpoint saved by the official train.py")
    add_out_argument(p, "model folder to write: config.json + model.safetensors", metavar="DIR")
    p.add_argument("--sam-checkpoint", default="pretrained",
                   help="the official MobileSAM / EfficientSAM file the model was trained from "
                   "(default 'pretrained': the one in the weights cache, downloaded once)")
    p.add_argument("--self-contained", action="store_true",
                   help="also store the frozen SAM tensors (the folder then loads without the SAM file)")
    p.add_argument("--json", default=None, metavar="OUT",
                   help="write the conversion report here ('-' = stdout)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from graspsam.modeling.official import convert_official_checkpoint
    from graspsam.modeling.weights import CheckpointError

    out = Path(resolve_out(args))
    if out.suffix in (".pth", ".pt", ".safetensors") or (out.exists() and not out.is_dir()):
        raise UsageError(f"--out {out} must be a folder (it gets config.json and model.safetensors)")
    try:
        report = convert_official_checkpoint(
            args.checkpoint, out, sam_checkpoint=args.sam_checkpoint, self_contained=args.self_contained
        )
    except CheckpointError as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {report['out']}: {report['model']}, {report['mapped']} tensors; dropped "
          f"{len(report['dropped'])} official keys (aliases of the same tensors, and layers the official "
          "forward never uses)")
    write_json(report, args.json)
    return 0
