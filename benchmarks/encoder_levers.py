"""Speed levers on the image encoder, one variant per process (run each variant separately, alternating):

    python benchmarks/encoder_levers.py eager          # the default: eager, fast paths on
    python benchmarks/encoder_levers.py sdpa           # TinyViT window attention through SDPA
    python benchmarks/encoder_levers.py compile        # torch.compile (inductor), fast paths on
    python benchmarks/encoder_levers.py compile-plain  # torch.compile, fast paths off
    python benchmarks/encoder_levers.py plain          # eager, fast paths off (the reference computation)

Prints the median encoder seconds over ``--repeats`` calls after one warm-up, and the largest
``|d| / (1 + |ref|)`` of the image embedding against the plain eager computation in the same process.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time

import torch
import torch.nn.functional as F

from graspsam.modeling import tiny_vit
from graspsam.modeling.fast_paths import fast_paths
from graspsam.modeling.registry import build_graspsam

VARIANTS = ("eager", "sdpa", "compile", "compile-plain", "plain")


def _sdpa_forward(self: tiny_vit.Attention, x: torch.Tensor) -> torch.Tensor:
    b, n, _ = x.shape
    x = self.norm(x)
    q, k, v = self.qkv(x).view(b, n, self.num_heads, 3, self.key_dim).permute(3, 0, 2, 1, 4).unbind(0)
    bias = self.attention_biases[:, self.attention_bias_idxs].to(q.dtype)
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
    return self.proj(out.transpose(1, 2).reshape(b, n, -1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("variant", choices=VARIANTS)
    ap.add_argument("--backbone", default="mobile_sam")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = build_graspsam(f"graspsam_{args.backbone}_rein").eval()
    s = model.img_size
    x = torch.randn(1, 3, s, s, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode(), fast_paths(False):
        reference = model.encode_image(x).embedding
    plain = args.variant in ("compile-plain", "plain")
    encode = model.encode_image
    with contextlib.ExitStack() as stack:
        stack.enter_context(torch.inference_mode())
        if plain:
            stack.enter_context(fast_paths(False))
        if args.variant == "sdpa":
            tiny_vit.Attention.forward = _sdpa_forward
        compile_s = None
        if args.variant.startswith("compile"):
            encode = torch.compile(model.encode_image)
            t = time.perf_counter()
            encode(x)
            compile_s = time.perf_counter() - t
        out = encode(x).embedding  # warm-up
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            encode(x)
            times.append(time.perf_counter() - t)
    times.sort()
    print(json.dumps({
        "variant": args.variant, "backbone": args.backbone, "threads": args.threads,
        "encoder_s_median": times[len(times) // 2], "encoder_s_min": times[0], "compile_s": compile_s,
        "max_rel_diff_vs_plain": float(((out - reference).abs() / (1 + reference.abs())).max()),
    }))


if __name__ == "__main__":
    main()
