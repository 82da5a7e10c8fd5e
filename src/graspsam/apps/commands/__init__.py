"""One module per ``graspsam`` subcommand; each exposes ``register(subparsers)``.

A command module sets ``func`` on its parser (``parser.set_defaults(func=run)``); ``run(args)``
returns the process exit code. Heavy imports happen inside ``run`` so ``graspsam --help`` stays fast.
"""

# Order here is the order shown by ``graspsam --help``.
COMMAND_MODULES = [
    "info",
    "data",
    "sim",
    "train",
    "eval",
    "compare",
    "predict",
    "demo",
    "serve",
    "benchmark",
    "export",
    "convert",
    "weights",
]
