"""graspsam serve: the HTTP API and the click-to-grasp web page (FastAPI + uvicorn, the demo extra).

Open http://HOST:PORT/ for the page, /docs for the interactive OpenAPI documentation.
"""

from __future__ import annotations

import argparse

from graspsam.apps.commands.common import UsageError, load_model_for_command, warn_deprecated
from graspsam.inference.language import DEFAULT_GROUNDING_MODEL, GroundingDINO

HELP = "HTTP API + web page: upload an image, click, get grasps as JSON"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve", help=HELP, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument(
        "--model",
        action="append",
        default=None,
        help="model name or checkpoint (repeatable; the first is the default; default graspsam_default)",
    )
    p.add_argument(
        "--grounding-model",
        default=None,
        help="Grounding DINO folder or hub id for text prompts (loaded on the first text prompt)",
    )
    p.add_argument("--box-threshold", type=float, default=0.35)
    p.add_argument("--max-upload-mb", type=float, default=20.0, help="largest accepted request body")
    p.add_argument("--cache-mb", type=float, default=512.0,
                   help="memory for encoded images per model (originals + embeddings), least recent dropped")
    # Earlier releases bounded the cache by a number of images; that bound is kept for one release.
    p.add_argument("--cache-size", type=int, default=None, metavar="N", help=argparse.SUPPRESS)
    p.add_argument("--precision", choices=("float32", "bfloat16", "int8"), default="float32",
                   help="int8: the image encoder's linear layers quantised (CPU; not float32-exact)")
    p.add_argument("--device", default="cpu")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.cache_size is not None:
        warn_deprecated(f"--cache-size {args.cache_size} (encoded images per model)",
                        "--cache-mb MB (memory for encoded images per model)")
        if args.cache_size < 1:
            raise UsageError(f"--cache-size must be >= 1, got {args.cache_size}")
    try:
        import uvicorn

        from graspsam.apps.server import create_app
    except ImportError as exc:
        raise UsageError(f"serve needs the demo extra: pip install 'graspsam[demo]' ({exc})") from None
    from graspsam.inference import GraspPredictor

    specs = args.model or ["graspsam_default"]
    if args.max_upload_mb <= 0 or args.cache_mb < 0:
        raise UsageError("--max-upload-mb must be > 0 and --cache-mb >= 0")
    # Load every model now, so a bad name fails here with a message rather than on the first request.
    models = {}
    for spec in specs:
        model = load_model_for_command(spec, device=args.device)
        models[str(spec)] = GraspPredictor(model, device=args.device, precision=args.precision)


    def factory() -> GroundingDINO:
        # Called on the first text prompt, outside any model's lock; a failure is remembered.
        return GroundingDINO(args.grounding_model or DEFAULT_GROUNDING_MODEL,
                             box_threshold=args.box_threshold, device=args.device)

    app = create_app(
        models,
        max_upload_bytes=int(args.max_upload_mb * 1024 * 1024),
        cache_bytes=int(args.cache_mb * 1024 * 1024),
        cache_items=args.cache_size,
        text_detector_factory=factory,
    )
    print(f"graspsam serve: http://{args.host}:{args.port}/ (API docs at /docs), models: {', '.join(models)}")
    uvicorn.run(app, host=args.host, port=args.port, log_level="info")
    return 0
