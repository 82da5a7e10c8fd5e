"""graspsam train [CONFIG.yaml] [key=value ...]: train GraspSAM or a baseline with Lightning."""

from __future__ import annotations

import argparse
from typing import Any

from graspsam.apps.commands.common import UsageError, add_deprecated_alias, prompt_kind_type

# The prompt kinds (graspsam.structures.prompts.PROMPT_KINDS) training samples from masks.
TRAIN_PROMPTS = ("1point", "3points", "5points", "10points", "box", "mixed")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "train",
        help="train GraspSAM or a baseline (YAML config + key=value overrides)",
        description="Train with the paper's recipe by default. Overrides are dotted keys (optim.lr=3e-5) "
        "or aliases: dataset, backbone, adapter, prompt, image_size, batch_size, epochs, precision, seed, "
        "arch, devices, strategy, num_nodes, output_dir.",
    )
    p.add_argument("config", nargs="?", help="YAML config file (see configs/)")
    p.add_argument("overrides", nargs="*", help="key=value overrides")
    p.add_argument("--data", action="append", metavar="FORMAT:ROOT", help="dataset(s); repeat for several")
    p.add_argument("--backbone")
    p.add_argument("--adapter", choices=("rein", "lora", "none"))
    p.add_argument("--arch", choices=("graspsam", "ggcnn", "grconvnet"))
    p.add_argument("--prompt", type=prompt_kind_type(TRAIN_PROMPTS), choices=TRAIN_PROMPTS,
                   help="prompt kind the model is trained with")
    image_size = p.add_argument("--image-size", type=int, help="square input size in pixels")
    add_deprecated_alias(p, "--img-size", image_size)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--epochs", type=int)
    p.add_argument("--precision", choices=("32", "bf16-mixed"))
    p.add_argument("--seed", type=int)
    out = p.add_argument("--out", metavar="DIR", help="folder for the run folders (trainer.output_dir)")
    add_deprecated_alias(p, "--output-dir", out)
    p.add_argument("--devices")
    p.add_argument("--strategy")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.set_defaults(func=run, takes_overrides=True)


def _flag_overrides(args: argparse.Namespace) -> list[str]:
    out = []
    if args.data:
        out.append("data.datasets=[" + ",".join(args.data) + "]")
    for flag, key in (
        ("backbone", "model.backbone"),
        ("adapter", "model.adapter"),
        ("arch", "model.arch"),
        ("prompt", "prompt.train"),
        ("image_size", "model.img_size"),
        ("batch_size", "trainer.batch_size"),
        ("epochs", "trainer.epochs"),
        ("precision", "trainer.precision"),
        ("seed", "trainer.seed"),
        ("out", "trainer.output_dir"),
        ("devices", "trainer.devices"),
        ("strategy", "trainer.strategy"),
    ):
        value = getattr(args, flag)
        if value is not None:
            out.append(f"{key}={value}")
    return out


def run(args: argparse.Namespace) -> int:
    from graspsam.training.config import load_config

    config_file, overrides = args.config, list(args.overrides)
    if config_file is not None and "=" in config_file and not config_file.endswith((".yaml", ".yml")):
        overrides.insert(0, config_file)  # no file, only overrides
        config_file = None
    try:
        config = load_config(config_file, overrides + _flag_overrides(args))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.print_config:
        import yaml

        print(yaml.safe_dump(config.to_dict(), sort_keys=False))
        return 0
    if not config.data.datasets:
        raise UsageError("no dataset: pass --data FORMAT:ROOT or set data.datasets in the config")
    from graspsam.training.engine import train

    try:
        result = train(config)
    except (ValueError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from None
    print(f"run folder: {result.run_dir}")
    print(f"best checkpoint: {result.best_checkpoint}")
    print(f"steps: {result.global_step}, epochs: {result.epoch}")
    export = result.run_dir / "export"
    if export.exists():
        print(f"for evaluation: graspsam eval --model {export} --data ...")
    return 0
