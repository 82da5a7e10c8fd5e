"""Parameters and FLOPs of every registered GraspSAM configuration, beside the paper's table.

    python benchmarks/model_complexity.py [--points 10] [--tiny] [--json OUT]

Counts with ``torch.utils.flop_counter.FlopCounterMode`` on the meta device (no weights, no
arithmetic; about half a second per full-size model) at 1 x 3 x 1024 x 1024 with one prompt of
``--points`` foreground points. MACs = FLOPs / 2; the paper's "FLOPs (G)" column is MACs. See
``graspsam.modeling.complexity`` for the counting convention and why the parameter counts differ.
"""

from __future__ import annotations

import argparse
import time


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=10, help="points in the benchmark prompt (default 10)")
    parser.add_argument("--tiny", action="store_true", help="include the tiny test configurations")
    parser.add_argument("--json", metavar="OUT", default=None, help="write the rows as JSON ('-' = stdout)")
    args = parser.parse_args(argv)

    from graspsam.modeling.complexity import format_complexity_table, model_complexity
    from graspsam.modeling.registry import list_graspsam_models
    from graspsam.utils.io import write_json

    start = time.perf_counter()
    rows = [model_complexity(n, args.points) for n in list_graspsam_models(include_tiny=args.tiny)]
    elapsed = time.perf_counter() - start
    if args.json != "-":
        print(format_complexity_table(rows))
        print()
        print("counted the paper's way (SAM mask decoder twice, adapter not trainable):")
        for r in rows:
            if r.paper:
                print(
                    f"  {r.name:<36} total {r.paper_style_params_total / 1e6:6.2f} M "
                    f"(paper {r.paper['params_total'] / 1e6:.2f}), "
                    f"trainable {r.decoder_trainable / 1e6:.3f} M "
                    f"(paper {r.paper['params_trainable'] / 1e6:.2f})"
                )
        print(f"\n{len(rows)} configurations counted in {elapsed:.1f} s")
    write_json({"points": args.points, "seconds": elapsed, "models": [r.to_dict() for r in rows]}, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
