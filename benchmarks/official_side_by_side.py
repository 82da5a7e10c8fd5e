"""GraspSAM against the official GraspSAM code on this machine: same weights, outputs, speed.

    python benchmarks/official_side_by_side.py --official ~/src/GraspSAM [--pairs 3] [--json OUT]

``--official`` is a checkout of https://github.com/gist-ailab/GraspSAM (the authors' research code;
it has no licence, so nothing of it is shipped here: this script imports it from the folder given).
For each of MobileSAM+Rein (official ``vit_t_w_ad``) and EfficientSAM-Ti+Rein (``eff_vit_t_w_ad``):

1. **One set of random weights.** Our model is built with seeded random weights (BatchNorm statistics
   randomised too) and its frozen SAM part written as the official SAM checkpoint file the official
   code reads (``pretrained_checkpoint/mobile_sam.pt`` / ``pretrained_checkpoints/efficient_sam/
   efficient_sam_vitt.pt``, in a scratch folder). The official model is built from it; its trainable
   parts (Rein tokens and MLPs, Rein's scale, the HQ / grasp tokens, MLPs and convolutions, the grasp
   header) are then set to seeded random values and saved as ``train.py`` saves a checkpoint. That
   checkpoint is converted with ``graspsam convert`` into our model. Every tensor of both models is
   therefore the same.
2. **Outputs.** The same 1024 x 1024 image and 10-point prompt through both: mask logits, quality,
   cos, sin and width must agree to ``max |d| / (1 + |ref|) <= 1e-4``; the top-1 grasp of the official
   ``eval.py`` post-processing on the official maps against ``GraspPredictor(postprocess="paper")``
   on ours (centre px, angle deg, opening px).
3. **Speed**, each measurement in its own process, official and ours alternating, ``--pairs`` times
   (medians): end to end with 1 prompt (image -> top-1 grasp; official: ``total_forward`` +
   ``post_process_output`` + ``detect_grasps``; ours: ``set_image`` + ``predict_batch``), 10 prompts on
   one image (official: 10 such calls, it has no encode-once path; ours: one ``set_image`` and one
   ``predict_batch`` of 10), the image encoder (official ``image_encoder``; ours ``encode_backbone``),
   and a training step at batch 1 (forward with 10 points + the paper's loss + backward + AdamW), with
   the process's peak resident memory.

Where the official code needs ``timm`` or ``torchvision`` and they cannot be imported (torchvision
does not install beside every torch build), minimal stand-ins are put in their place: the three timm
helpers TinyViT uses (``to_2tuple``, ``trunc_normal_``, ``DropPath``) and empty torchvision modules
for imports the measured path never calls. Nothing in the official folder is changed.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path
from typing import Any

import numpy as np

VARIANTS = {  # our backbone -> (official sam_encoder_type, SAM file the official code reads, wrapped)
    "mobile_sam": ("vit_t_w_ad", "pretrained_checkpoint/mobile_sam.pt", False),
    "efficient_sam_vitt": ("eff_vit_t_w_ad", "pretrained_checkpoints/efficient_sam/efficient_sam_vitt.pt",
                           True),
}
TOLERANCE = 1e-4
POINTS = 10
HOW_TO_GET = """\
This compares GraspSAM with the official GraspSAM code, which is not part of this package.
Get it and point --official at the folder:

    git clone https://github.com/gist-ailab/GraspSAM
    python benchmarks/official_side_by_side.py --official GraspSAM

It needs torch, numpy and scikit-image (and uses timm / torchvision where they import).
No pretrained weights are needed: both models get the same random weights."""


# --- shared -----------------------------------------------------------------------------------------


def _inputs(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 1024 x 1024 RGB image and 10 foreground points (x, y) in its central part."""
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (1024, 1024, 3), dtype=np.uint8)
    points = np.round(rng.uniform(300, 724, size=(POINTS, 2)))
    return image, points


def _prompts(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed + 100)
    return [np.round(rng.uniform(300, 724, size=(POINTS, 2))) for _ in range(n)]


def _normalised(image: np.ndarray):
    """The official dataset's input: (x - SAM mean) / SAM std on the 0-255 scale, CHW float32."""
    import torch

    mean = np.array([123.675, 116.28, 103.53], np.float32)
    std = np.array([58.395, 57.12, 57.375], np.float32)
    return torch.from_numpy(((image.astype(np.float32) - mean) / std).transpose(2, 0, 1).copy())[None]


def _random_like(name: str, t, gen):
    """Seeded random values of a sensible scale for tensor ``name`` (weights, norms, biases, scales)."""
    import torch

    if t.ndim == 0:  # Rein's learnable scale (0.001 at init: too small to test the adapter path)
        return torch.tensor(0.3 + 0.2 * torch.rand((), generator=gen).item(), dtype=t.dtype)
    if name.endswith("running_var"):
        return 0.5 + torch.rand(t.shape, generator=gen, dtype=t.dtype)
    if name.endswith("running_mean"):
        return 0.1 * torch.randn(t.shape, generator=gen, dtype=t.dtype)
    if t.ndim == 1 and name.endswith("weight"):  # a norm's scale
        return 1 + 0.1 * torch.randn(t.shape, generator=gen, dtype=t.dtype)
    if t.ndim == 1:
        return 0.05 * torch.randn(t.shape, generator=gen, dtype=t.dtype)
    if t.numel() == 1:  # the grasp header's 1x1 scalars: positive, so ReLU'd quality / width are not 0
        return (1 + 0.2 * torch.randn(t.shape, generator=gen, dtype=t.dtype)).abs()
    fan_in = t[0].numel() if t.ndim > 1 else t.numel()
    return torch.randn(t.shape, generator=gen, dtype=t.dtype) * (1.0 / max(fan_in, 1)) ** 0.5


def _peak_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


_CPU: dict[str, float] = {}  # process CPU seconds of the last _median_time, per result key


def _median_time(fn, repeats: int = 1, warmup: bool = True, key: str = "") -> float:
    """Median wall seconds of ``fn``; its process CPU seconds (all threads) go to ``_CPU[key]``: on a
    shared machine the wall time includes waiting for a core, the CPU time much less so."""
    if warmup:
        fn()
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    _CPU[key] = statistics.median(cpu)
    return statistics.median(times)


# --- the official side (runs in a child process, cwd = the scratch folder) ---------------------------


def _stand_in_missing_modules() -> list[str]:
    """Put minimal modules in place of timm / torchvision where they do not import (see the docstring)."""
    import collections.abc

    import torch
    from torch import nn

    standins = []
    try:
        import timm.models.layers
        import timm.models.registry  # noqa: F401
    except Exception:
        class DropPath(nn.Module):
            def __init__(self, drop_prob: float = 0.0, scale_by_keep: bool = True) -> None:
                super().__init__()
                self.drop_prob = drop_prob

            def forward(self, x):
                if self.drop_prob == 0.0 or not self.training:
                    return x
                keep = 1 - self.drop_prob
                return x * x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep) / keep

        layers = types.ModuleType("timm.models.layers")
        layers.DropPath = DropPath
        layers.to_2tuple = lambda x: tuple(x) if isinstance(x, collections.abc.Iterable) else (x, x)
        layers.trunc_normal_ = lambda t, mean=0.0, std=1.0, a=-2.0, b=2.0: nn.init.trunc_normal_(
            t, mean, std, a, b)
        registry = types.ModuleType("timm.models.registry")
        registry.register_model = lambda fn: fn
        for name, mod in (("timm", types.ModuleType("timm")),
                          ("timm.models", types.ModuleType("timm.models")),
                          ("timm.models.layers", layers), ("timm.models.registry", registry)):
            sys.modules[name] = mod
        standins.append("timm")
    try:
        import torchvision  # noqa: F401
    except Exception:
        def unavailable(*args, **kwargs):
            raise RuntimeError("torchvision is not available in this environment")

        for name in ("torchvision", "torchvision.ops", "torchvision.ops.boxes", "torchvision.transforms",
                     "torchvision.transforms.functional"):
            mod = types.ModuleType(name)
            for attr in ("batched_nms", "box_area", "resize", "to_pil_image"):
                setattr(mod, attr, unavailable)
            sys.modules[name] = mod
        standins.append("torchvision")
    del torch
    return standins


def _official_postprocess(official: Path):
    """``post_process_output`` from the official ``eval.py`` (its module imports the datasets, which
    need more than the model does, so only that function is compiled from the file)."""
    import torch
    import torch.nn.functional as F
    from skimage.filters import gaussian

    tree = ast.parse((official / "eval.py").read_text())
    fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "post_process_output")
    namespace: dict[str, Any] = {"torch": torch, "F": F, "gaussian": gaussian}
    exec(compile(ast.Module(body=[fn], type_ignores=[]), str(official / "eval.py"), "exec"), namespace)
    return namespace["post_process_output"]


def _build_official(official: Path, variant: str):
    import torch

    sys.path.insert(0, str(official))
    standins = _stand_in_missing_modules()
    from model import planar_grasp_sam  # the official module

    torch.manual_seed(0)
    model = planar_grasp_sam.PlanarGraspSAM(variant)
    return model, planar_grasp_sam, standins, _patch_deviations(model, variant)


# Where the official code deviates on purpose-free grounds and ours follows the pretrained model
# (docs/model.md, "Deviations"), the official model is patched so that the rest can be compared.
DEVIATIONS = {
    "vit_t_w_ad": "MobileSAM's two-way transformer MLPs: GELU -> ReLU (the activation MobileSAM's "
                  "pretrained decoder was trained with; the official code builds it with GELU)",
}


def _patch_deviations(model, variant: str) -> list[str]:
    from torch import nn

    if variant != "vit_t_w_ad":
        return []
    n = 0
    for module in model.mask_decoder.transformer.modules():
        is_mlp = hasattr(module, "lin1") and hasattr(module, "lin2")
        if is_mlp and isinstance(getattr(module, "act", None), nn.GELU):
            module.act = nn.ReLU()
            n += 1
    if n == 0:
        raise SystemExit("expected GELU MLPs in the official MobileSAM two-way transformer; found none")
    return [f"{DEVIATIONS[variant]}: {n} MLPs"]


def _official_named_tensors(module) -> dict[str, Any]:
    """Every persistent parameter and buffer: the adapter encoders' ``state_dict`` keeps only Rein's."""
    out = {}
    for mod_name, mod in module.named_modules():
        for name, p in list(mod._parameters.items()) + [
            (n, b) for n, b in mod._buffers.items() if n not in mod._non_persistent_buffers_set
        ]:
            if p is not None:
                out[f"{mod_name}.{name}" if mod_name else name] = p
    return out


def _official_forward(model, pgs, x, points):
    """``total_forward`` with the given points instead of points drawn from a ground-truth mask."""
    import torch

    pts = torch.as_tensor(points, dtype=torch.float32)[None]
    pgs.masks_sample_points = lambda masks, k=10: pts  # the official draw: k random mask pixels
    targets = {"masks": torch.ones(1, 1, x.shape[-2], x.shape[-1])}
    return model.total_forward(x, targets, input_type="10point")


def _official_top1(post, detect, grasps):
    q, ang, width = post(grasps[0], grasps[1], grasps[2], grasps[3])
    found = detect(q, ang, width_img=width, no_grasps=1)
    return [(float(g.center[1]), float(g.center[0]), float(g.angle), float(g.length)) for g in found]


def official_child(args: dict[str, Any]) -> dict[str, Any]:
    import torch

    torch.set_num_threads(args["threads"])
    official = Path(args["official"])
    variant = VARIANTS[args["backbone"]][0]
    model, pgs, standins, patched = _build_official(official, variant)
    sys.path.insert(0, str(official))
    from data.utils.grasp_utils import detect_grasps

    post = _official_postprocess(official)
    task = args["task"]
    if task == "keys":
        return {"keys": {k: list(v.shape) for k, v in model.state_dict().items()}}
    if task == "init":
        # The frozen parts must have come from our SAM file, every tensor (strict=False upstream).
        sam_file = torch.load(VARIANTS[args["backbone"]][1], weights_only=True)
        sam_file = sam_file.get("model", sam_file)
        ours = {}
        for part in ("image_encoder", "prompt_encoder", "mask_decoder"):
            for k, v in _official_named_tensors(getattr(model, part)).items():
                ours[f"{part}.{k}"] = v
        unread = sorted(k for k in ours if "reins" not in k and k not in sam_file)
        differ = sorted(k for k in sam_file if k in ours and not torch.equal(ours[k], sam_file[k]))
        if unread or differ:
            raise SystemExit(f"official model did not take the SAM file: missing {unread[:5]}, "
                             f"different {differ[:5]}")
        gen = torch.Generator().manual_seed(1)
        trainable = {k: v for k, v in model.named_parameters() if v.requires_grad or "reins" in k}
        trainable.update(
            {k: v for k, v in model.state_dict(keep_vars=True).items() if k.startswith("decoder.")
             and not k.startswith(("decoder.mask_decoder.", "decoder.transformer.", "decoder.iou_",
                                   "decoder.mask_tokens", "decoder.output_"))}
        )
        with torch.no_grad():
            for name in sorted(trainable):
                t = trainable[name]
                t.copy_(_random_like(name, t, gen))
        model.eval()  # refreshes TinyViT's attention-bias cache from the (unchanged) biases
        torch.save({"epoch": 0, "model": model.state_dict(), "optimizer": {}, "scheduler": {}},
                   "official_train.pth")
        image, points = _inputs()
        x = _normalised(image)
        with torch.no_grad():
            grasps, mask = _official_forward(model, pgs, x, points)
        out = {"mask": mask[0, 0], "quality": grasps[0][0], "angle_cos": grasps[1][0],
               "angle_sin": grasps[2][0], "width": grasps[3][0]}
        torch.save({k: v.contiguous() for k, v in out.items()}, "official_out.pt")
        return {"standins": standins, "patched": patched, "top1": _official_top1(post, detect_grasps, grasps),
                "trainable_tensors": len(trainable)}
    state = torch.load("official_train.pth", weights_only=True)["model"]
    _, unexpected = model.load_state_dict(state, strict=False)
    if unexpected:
        raise SystemExit(f"unexpected keys {unexpected[:5]}")
    image, points = _inputs()
    x = _normalised(image)
    res: dict[str, Any] = {"task": task}
    if task == "infer":
        model.eval()
        many = _prompts(10, 0)

        def e2e(pts):
            grasps, _ = _official_forward(model, pgs, x, pts)
            return _official_top1(post, detect_grasps, grasps)

        with torch.no_grad():
            res["encoder_s"] = _median_time(key="encoder_s", fn=lambda: model.image_encoder(x))
            res["e2e_1_s"] = _median_time(key="e2e_1_s", fn=lambda: e2e(points))
            # 10 separate calls (warmed up by the 1-prompt timing): the official code has no encode-once path.
            res["e2e_10_s"] = _median_time(key="e2e_10_s", fn=lambda: [e2e(p) for p in many], warmup=False)
    elif task == "train":
        model.train()  # the official adapter encoders make only Rein trainable here (train.py's order)
        params = [p for p in model.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=1e-5)
        targets = _train_targets(torch)
        targets_official = {"masks": targets["mask_full"], "grasps": targets["maps_full"]}

        def step():
            opt.zero_grad()
            grasps, mask = _official_forward(model, pgs, x, points)
            loss = model.compute_loss(grasps, mask, targets_official, g_s=2.0, m_s=1.0, p=1, c=1, s=1, w=1)
            loss["loss"].backward()
            opt.step()

        res["train_s"] = _median_time(key="train_s", fn=step)
        res["trainable_params"] = sum(p.numel() for p in params)
    res["cpu_s"] = dict(_CPU)
    res["peak_gb"] = _peak_gb()
    return res


def _train_targets(torch):
    """A square object mask with a grasp region, at 1024 px (official) and 256 px (ours)."""
    m = torch.zeros(1, 1, 1024, 1024)
    m[..., 300:724, 300:724] = 1
    q = torch.zeros_like(m)
    q[..., 450:574, 400:624] = 1
    maps = [q, torch.cos(0.6 * q), torch.sin(0.6 * q), 0.2 * q]
    small = torch.nn.functional.interpolate
    return {
        "mask_full": m,
        "maps_full": maps,
        "mask": small(m, size=(256, 256)),
        "maps": [small(t, size=(256, 256), mode="bilinear", align_corners=True) for t in maps],
    }


# --- our side -----------------------------------------------------------------------------------------


def prepare_sam_file(backbone: str, folder: Path) -> Path:
    """Our model's frozen SAM, with random BatchNorm statistics, as the official SAM checkpoint file."""
    import torch

    from graspsam.modeling.registry import build_graspsam

    model = build_graspsam(f"graspsam_{backbone}_rein", seed=0)
    gen = torch.Generator().manual_seed(2)
    state = {}
    for name, t in sorted(model.sam.state_dict().items()):
        if name.endswith(("running_var", "running_mean")):
            t = _random_like(name, t, gen)
        state[name] = t.contiguous().clone()
    path = folder / VARIANTS[backbone][1]
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": state} if VARIANTS[backbone][2] else state, path)
    return path


def _our_model(folder: Path, backbone: str):
    from graspsam.modeling.serialization import load_graspsam

    return load_graspsam(folder / "ours", sam_checkpoint=folder / VARIANTS[backbone][1])


class _OfficialMaps:
    """Our model with its decoder's outputs replaced by the official model's maps (for decoding them)."""

    def __init__(self, model, ref: dict[str, Any]) -> None:
        self._model, self._ref = model, ref

    def __getattr__(self, name: str):
        return getattr(self._model, name)

    def eval(self):
        return self

    def to(self, *args, **kwargs):
        return self

    def decode(self, features, point_coords=None, point_labels=None, boxes=None):
        from graspsam.modeling.graspsam import GraspOutput

        return GraspOutput(**{k: v[None, None] for k, v in self._ref.items()})


def ours_child(args: dict[str, Any]) -> dict[str, Any]:
    import torch

    torch.set_num_threads(args["threads"])
    from graspsam.inference.predictor import GraspPredictor

    folder = Path(".")
    model = _our_model(folder, args["backbone"])
    image, points = _inputs()
    task = args["task"]
    res: dict[str, Any] = {"task": task}
    if task == "compare":
        ref = torch.load("official_out.pt", weights_only=True)
        model.eval()
        x, _ = model.preprocess(image)
        with torch.inference_mode():
            out = model(x, torch.as_tensor(points, dtype=torch.float32)[None, None],
                        torch.ones(1, 1, POINTS, dtype=torch.long))
        diffs = {}
        for k in ("mask", "quality", "angle_cos", "angle_sin", "width"):
            a, r = getattr(out, k)[0, 0].float(), ref[k].float()
            diffs[k] = float(((a - r).abs() / (1 + r.abs())).max())
        res["max_rel_diff"] = diffs
        def top1(m) -> list[tuple[float, float, float, float]]:
            pred = GraspPredictor(m, postprocess="paper")
            pred.set_image(image)
            g = pred.predict(point_coords=points, point_labels=np.ones(POINTS), top_k=1).grasps
            return [(float(g.center[i, 0]), float(g.center[i, 1]), float(g.angle[i]), float(g.width[i]))
                    for i in range(len(g))]

        res["top1"] = top1(model)  # our model, our decoding
        res["top1_on_official_maps"] = top1(_OfficialMaps(model, ref))  # our decoding, the official maps
        return res
    if task == "infer":
        pred = GraspPredictor(model, postprocess="paper")
        many = [{"point_coords": p, "point_labels": np.ones(POINTS)} for p in _prompts(10, 0)]
        one = [{"point_coords": points, "point_labels": np.ones(POINTS)}]
        x, _ = model.preprocess(image)
        x = x.contiguous(memory_format=torch.channels_last)  # as the predictor feeds its model
        with torch.inference_mode():
            res["encoder_s"] = _median_time(key="encoder_s", fn=lambda: model.encode_backbone(x))

        def e2e(prompts):
            pred.set_image(image)
            return pred.predict_batch(prompts)

        res["e2e_1_s"] = _median_time(key="e2e_1_s", fn=lambda: e2e(one))
        res["e2e_10_s"] = _median_time(key="e2e_10_s", fn=lambda: e2e(many), warmup=False)
    elif task == "train":
        from graspsam.training.config import LossConfig
        from graspsam.training.losses import GraspLoss
        from graspsam.utils.cpu_memory import reuse_freed_memory

        reuse_freed_memory()  # what `graspsam train` does on a CPU run
        model.train()
        params = [p for p in model.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=1e-5)
        crit = GraspLoss(LossConfig())
        t = _train_targets(torch)
        target = {"mask": t["mask"], "quality": t["maps"][0], "angle_cos": t["maps"][1],
                  "angle_sin": t["maps"][2], "width": t["maps"][3]}
        x, _ = model.preprocess(image)
        coords = torch.as_tensor(points, dtype=torch.float32)[None, None]
        labels = torch.ones(1, 1, POINTS, dtype=torch.long)

        def step():
            opt.zero_grad(set_to_none=True)
            out = model.decode(model.encode_image(x), coords, labels)
            crit(out, target).total.backward()
            opt.step()

        res["train_s"] = _median_time(key="train_s", fn=step)
        res["trainable_params"] = sum(p.numel() for p in params)
    res["cpu_s"] = dict(_CPU)
    res["peak_gb"] = _peak_gb()
    return res


# --- driver ---------------------------------------------------------------------------------------------


def _run_child(side: str, args: dict[str, Any], cwd: Path) -> dict[str, Any]:
    env = dict(os.environ)
    src = str(Path(__file__).resolve().parents[1] / "src")
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--_child", side, "--_args", json.dumps(args)],
        cwd=cwd, env=env, capture_output=True, text=True,
    )
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not line:
        tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-15:])
        raise SystemExit(f"{side} {args.get('task')} ({args.get('backbone')}) failed:\n{tail}")
    return json.loads(line[-1][7:])


def check_backbone(official: Path, backbone: str, folder: Path, threads: int) -> dict[str, Any]:
    """Steps 1 and 2 of the module docstring; returns the agreement report."""
    from graspsam.modeling.official import convert_official_checkpoint

    prepare_sam_file(backbone, folder)
    base = {"official": str(official), "backbone": backbone, "threads": threads}
    init = _run_child("official", {**base, "task": "init"}, folder)
    converted = convert_official_checkpoint(folder / "official_train.pth", folder / "ours",
                                            sam_checkpoint=folder / VARIANTS[backbone][1])
    ours = _run_child("ours", {**base, "task": "compare"}, folder)

    def difference(a: list, b: list) -> dict[str, float]:
        if not a or not b:
            return {"grasps": f"official {len(a)}, ours {len(b)}"}
        (ox, oy, oa, ow), (cx, cy, ca, cw) = a[0], b[0]
        d = (ca - oa + np.pi / 2) % np.pi - np.pi / 2
        return {"centre_px": float(np.hypot(cx - ox, cy - oy)), "angle_deg": float(abs(np.degrees(d))),
                "opening_px": float(abs(cw - ow))}
    return {
        "official_stand_ins": init["standins"],
        "official_patched": init["patched"],
        "official_trainable_tensors_randomised": init["trainable_tensors"],
        "converted_keys": converted.get("mapped"),
        "dropped_official_keys": converted.get("dropped"),
        "max_rel_diff": ours["max_rel_diff"],
        "agree": all(v <= TOLERANCE for v in ours["max_rel_diff"].values()),
        "top1_official": init["top1"],
        "top1_ours": ours["top1"],
        "top1_difference": difference(init["top1"], ours["top1"]),
        "top1_difference_same_maps": difference(init["top1"], ours["top1_on_official_maps"]),
    }


def time_backbone(official: Path, backbone: str, folder: Path, threads: int, pairs: int,
                  log) -> dict[str, Any]:
    base = {"official": str(official), "backbone": backbone, "threads": threads}
    runs: dict[str, list[dict[str, Any]]] = {"official": [], "ours": []}
    for i in range(pairs):
        for task in ("infer", "train"):
            for side in ("official", "ours") if i % 2 == 0 else ("ours", "official"):
                r = _run_child(side, {**base, "task": task}, folder)
                runs[side].append(r)
                log(f"  pair {i + 1}/{pairs} {side:<8} {task}: "
                    + ", ".join(f"{k} {v:.3g}" for k, v in r.items() if isinstance(v, float))
                    + " | CPU s " + ", ".join(f"{k} {v:.3g}" for k, v in r["cpu_s"].items()))
    med = {}
    for side, rs in runs.items():
        med[side] = {}
        for key in ("e2e_1_s", "e2e_10_s", "encoder_s", "train_s"):
            med[side][key] = statistics.median(r[key] for r in rs if key in r)
            med[side][f"cpu_{key}"] = statistics.median(r["cpu_s"][key] for r in rs if key in r)
        med[side]["train_peak_gb"] = statistics.median(r["peak_gb"] for r in rs if r["task"] == "train")
    return {"median": med, "runs": runs}


ROWS = (("end to end, 1 prompt", "e2e_1_s"), ("10 prompts on one image", "e2e_10_s"),
        ("image encoder", "encoder_s"), ("train step, batch 1", "train_s"))


def format_table(name: str, med: dict[str, dict[str, float]]) -> str:
    lines = [f"| {name} | official | ours | ratio | ratio of CPU s |", "|---|---|---|---|---|"]
    for label, key in ROWS:
        o, u = med["official"][key], med["ours"][key]
        extra_o = extra_u = ""
        if key == "train_s":
            extra_o = f", {med['official']['train_peak_gb']:.2f} GB"
            extra_u = f", {med['ours']['train_peak_gb']:.2f} GB"
        cpu = med["official"][f"cpu_{key}"] / med["ours"][f"cpu_{key}"]
        lines.append(f"| {label} | {o:.2f} s{extra_o} | {u:.2f} s{extra_u} | {o / u:.2f}x | {cpu:.2f}x |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=HOW_TO_GET)
    ap.add_argument("--official", default=None, metavar="DIR", help="a checkout of gist-ailab/GraspSAM")
    ap.add_argument("--backbones", default="mobile_sam,efficient_sam_vitt")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--pairs", type=int, default=3, help="interleaved official/ours pairs per measurement")
    ap.add_argument("--no-timing", action="store_true", help="only the weight and output agreement check")
    ap.add_argument("--json", default=None, metavar="OUT")
    ap.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_args", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a._child:
        fn = official_child if a._child == "official" else ours_child
        result = fn(json.loads(a._args))
        print("RESULT " + json.dumps(result))
        return 0
    if a.official is None:
        print(HOW_TO_GET)
        return 2
    official = Path(a.official).expanduser().resolve()
    if not (official / "model" / "planar_grasp_sam.py").is_file() or not (official / "eval.py").is_file():
        print(f"{official} is not a checkout of the official GraspSAM code (no model/planar_grasp_sam.py "
              f"or eval.py)\n\n{HOW_TO_GET}")
        return 2
    report: dict[str, Any] = {"threads": a.threads, "pairs": a.pairs, "results": {}}
    ok = True
    for backbone in a.backbones.split(","):
        if backbone not in VARIANTS:
            print(f"unknown backbone {backbone!r}; choose from {', '.join(VARIANTS)}")
            return 2
        with tempfile.TemporaryDirectory(prefix=f"graspsam_official_{backbone}_") as tmp:
            folder = Path(tmp)
            print(f"{backbone}+rein (official {VARIANTS[backbone][0]}): checking weights and outputs ...")
            check = check_backbone(official, backbone, folder, a.threads)
            entry: dict[str, Any] = {"check": check}
            diffs = ", ".join(f"{k} {v:.1e}" for k, v in check["max_rel_diff"].items())
            print(f"  max |d| / (1 + |ref|): {diffs}"
                  + f" -> {'agree' if check['agree'] else 'DIFFER'} (tolerance {TOLERANCE:g})")
            print("  top-1 grasp, official eval.py decoding vs GraspPredictor(postprocess='paper'): on the "
                  f"official maps {check['top1_difference_same_maps']}; each on its own model's maps "
                  f"{check['top1_difference']}")
            for note in check["official_patched"]:
                print(f"  official model patched: {note}")
            if check["official_stand_ins"]:
                print(f"  official side ran with stand-ins for: {', '.join(check['official_stand_ins'])}")
            ok &= check["agree"]
            if not a.no_timing:
                entry["timing"] = time_backbone(official, backbone, folder, a.threads, a.pairs, print)
                name = {"mobile_sam": "MobileSAM + Rein",
                        "efficient_sam_vitt": "EfficientSAM-Ti + Rein"}[backbone]
                print(format_table(name, entry["timing"]["median"]))
            report["results"][backbone] = entry
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
