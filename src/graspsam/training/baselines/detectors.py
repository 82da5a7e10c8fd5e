"""The paper's two-stage baselines as detectors: SAM segments the prompted object, then GG-CNN or
GR-ConvNet predicts grasps on the masked image (Table I, marked *).

Registered names: ``ggcnn`` and ``grconvnet`` (``build_detector("ggcnn", checkpoint=DIR)``), and a
checkpoint loader so ``graspsam eval --model runs/x/export`` works for a trained baseline.

Input of the grasp network (training and inference alike, :func:`baseline_input`): the image with
everything outside the object's mask set to 0, stretched to ``s x s`` (GG-CNN 300, GR-ConvNet 224),
RGB scaled to [0, 1] minus its mean (GR-ConvNet's normalisation), depth with NaN filled, minus its
mean, clipped to [-1, 1] (GG-CNN's). Width targets are opening / (s / 2), the GR-ConvNet convention,
decoded with the same constant (not GR-ConvNet's inconsistent x150).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from graspsam.data.transforms import DIHEDRAL
from graspsam.inference.detector import (
    GraspPrediction,
    GroundTruth,
    register_checkpoint_loader,
    register_detector,
)
from graspsam.structures.grasps import Grasps
from graspsam.structures.prompts import Prompt

BASELINE_INPUT_SIZE = {"ggcnn": 300, "grconvnet": 224}
MAP_FIELDS = ("quality", "angle_cos", "angle_sin", "width")  # what the grasp networks predict
_CHANNELS = {"rgb": 3, "depth": 1, "rgbd": 4}


def modality_channels(modality: str) -> int:
    if modality not in _CHANNELS:
        raise ValueError(f"baseline modality must be rgb, depth or rgbd, got {modality!r}")
    return _CHANNELS[modality]


def _resize(array: np.ndarray, size: int, resample: int) -> np.ndarray:
    return np.asarray(Image.fromarray(array).resize((size, size), resample))


def baseline_input(
    image: np.ndarray, mask: np.ndarray, depth: np.ndarray | None, size: int, modality: str
) -> np.ndarray:
    """``(C, size, size)`` float32: the masked, stretched, normalised network input."""
    mask = np.asarray(mask, bool)
    chans = []
    if modality in ("rgb", "rgbd"):
        rgb = np.where(mask[..., None], image, 0).astype(np.uint8)
        rgb = _resize(rgb, size, Image.BILINEAR).astype(np.float32) / 255.0
        chans += list((rgb - rgb.mean()).transpose(2, 0, 1))
    if modality in ("depth", "rgbd"):
        if depth is None:
            raise ValueError(f"baseline modality {modality!r} needs depth, but the sample has none")
        d = np.asarray(depth, np.float32).copy()
        valid = np.isfinite(d)
        d[~valid] = np.median(d[valid]) if valid.any() else 0.0  # holes: the median, not 0 m
        d = np.where(mask, d, d[mask].max() if mask.any() else 0.0).astype(np.float32)
        d = _resize(d, size, Image.BILINEAR)
        chans.append(np.clip(d - d.mean(), -1.0, 1.0))
    return np.stack(chans).astype(np.float32)


def baseline_transform(config: Any):
    """Training transform for the baselines: GT-masked input and maps at the network's resolution."""
    from graspsam.structures.grasp_maps import draw_grasp_maps

    m = config.model
    size = m.baseline_input_size or BASELINE_INPUT_SIZE[m.arch]

    def transform(sample: dict[str, Any], rng: np.random.Generator | None = None, prompt: str | None = None):
        image, mask = sample["image"], np.asarray(sample["mask"], bool)
        h, w = mask.shape
        x = baseline_input(image, mask, sample.get("depth"), size, m.baseline_modality)
        grasps = sample["grasps"].scaled(size / w, size / h)
        maps = draw_grasp_maps(grasps, (size, size), width_scale=size / 2, stride=1.0,
                               overlap=config.data.map_overlap)
        small_mask = _resize(mask.astype(np.uint8) * 255, size, Image.NEAREST) > 127
        out = {"image": torch.from_numpy(x), "mask": torch.from_numpy(small_mask[None].astype(np.float32))}
        for k, v in maps.as_tensors().items():
            out[k] = v[None]  # one prompt: [1, s, s]
        out["grasps"] = grasps  # network pixels, for the validation success rate
        return out

    return transform


class TwoStageDetector:
    """Plain SAM mask for the prompt, then the grasp network on the masked image."""

    def __init__(
        self,
        net: torch.nn.Module,
        arch: str,
        input_size: int,
        modality: str,
        sam: Any,
        device: str = "cpu",
        decode_kwargs: dict[str, Any] | None = None,
        tta: bool = False,
    ) -> None:
        self.net = net.eval().to(device)
        self.sam = sam.eval().to(device) if sam is not None else None
        self.arch, self.input_size, self.modality = arch, input_size, modality
        self.device = device
        self.decode_kwargs = decode_kwargs or {}
        # Test-time augmentation as GraspPredictor(tta=True): the grasp maps averaged over the 8
        # symmetries of the square network input (the SAM mask is computed once).
        self.tta = bool(tta)
        self.name = f"{arch}*"

    def _sam_masks(self, image: np.ndarray, prompts: list[Prompt]) -> list[np.ndarray]:
        x, tf = self.sam.preprocess(image)
        emb, _ = self.sam.image_encoder(x.to(self.device))
        masks = []
        for p in prompts:
            points = boxes = None
            if p.point_coords is not None:
                c = torch.as_tensor(tf.apply_coords(p.point_coords), dtype=torch.float32)[None]
                points = (c, torch.as_tensor(p.point_labels)[None])
            if p.box is not None:
                boxes = torch.as_tensor(tf.apply_boxes(p.box), dtype=torch.float32)[None]
            logits, _ = self.sam.predict_masks(emb, points, boxes, multimask_output=False)
            full = F.interpolate(
                logits[:, :1].float(), size=(tf.img_size, tf.img_size), mode="bilinear", align_corners=False
            )
            ih, iw = tf.input_size
            full = F.interpolate(
                full[..., :ih, :iw], size=tf.original_size, mode="bilinear", align_corners=False
            )
            masks.append((full[0, 0] > self.sam.mask_threshold).cpu().numpy())
        return masks

    @torch.no_grad()
    def grasp_maps(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """The network's maps for inputs ``[B, C, s, s]`` (:data:`MAP_FIELDS`, each ``[B, 1, s, s]``),
        averaged over the 8 symmetries when ``tta`` (cos 2θ / sin 2θ averaged as vectors)."""
        from graspsam.structures.grasp_maps import apply_dihedral, undo_dihedral_maps

        out = self.net(x)
        total = {k: getattr(out, k).float() for k in MAP_FIELDS}
        if not self.tta:
            return total
        for d in range(1, DIHEDRAL):
            o = self.net(apply_dihedral(x, d))
            back = undo_dihedral_maps({k: getattr(o, k).float() for k in MAP_FIELDS}, d)
            total = {k: total[k] + back[k] for k in MAP_FIELDS}
        return {k: v / DIHEDRAL for k, v in total.items()}

    @torch.no_grad()
    def predict(
        self,
        image: np.ndarray,
        prompts: list[Prompt],
        *,
        depth: np.ndarray | None = None,
        intrinsics: np.ndarray | None = None,
        ground_truth: list[GroundTruth] | None = None,
        top_k: int = 1,
    ) -> list[GraspPrediction]:
        from graspsam.structures.grasp_maps import decode_grasp_maps

        if any(p.text is not None for p in prompts):
            raise ValueError("the two-stage baselines take points or boxes; resolve text to a box first")
        t0 = time.perf_counter()
        masks = self._sam_masks(image, prompts)
        t1 = time.perf_counter()
        h, w = image.shape[:2]
        s = self.input_size
        out = []
        for mask in masks:
            x = torch.from_numpy(baseline_input(image, mask, depth, s, self.modality))[None].to(self.device)
            maps = self.grasp_maps(x)
            q, c, sn, wd = (maps[k][0, 0] for k in MAP_FIELDS)
            grasps = decode_grasp_maps(q, c, sn, wd, width_scale=s / 2, top_k=top_k, **self.decode_kwargs)[0]
            grasps = grasps.scaled(w / s, h / s) if len(grasps) else Grasps.empty()
            out.append(GraspPrediction(grasps=grasps, mask=mask))
        t2 = time.perf_counter()
        for p in out:
            p.timings = {"sam_ms": 1e3 * (t1 - t0), "grasp_ms": 1e3 * (t2 - t1) / max(1, len(out))}
        return out


def _load_sam(sam_backbone: str, sam_checkpoint: str | None, sam: Any) -> Any:
    if sam is not None:
        return sam
    from graspsam.modeling.backbones import build_sam
    from graspsam.training.module import resolve_sam_checkpoint

    # The paper segments with a pre-trained EfficientSAM (ViT-t) for every baseline: the official weights
    # from the cache (downloaded once, clear error offline) unless a file is given.
    return build_sam(sam_backbone, checkpoint=resolve_sam_checkpoint(sam_backbone, sam_checkpoint))


def load_baseline(
    path: str | Path,
    *,
    sam_backbone: str = "efficient_sam_vitt",
    sam_checkpoint: str | None = "pretrained",
    sam: Any = None,
    device: str = "cpu",
    tta: bool = False,
    postprocess: str = "default",
    **shared: Any,
) -> TwoStageDetector:
    """A trained baseline (an ``export/`` folder or a training checkpoint folder) as a detector;
    ``tta`` averages its grasp maps over the 8 symmetries (:meth:`TwoStageDetector.grasp_maps`).

    The maps are decoded at the network's own resolution; ``postprocess="paper"`` smooths the angle
    map itself, as GG-CNN's post-processing (the official evaluation's) does."""
    from safetensors.torch import load_file

    from graspsam.inference.detector import check_shared_options

    check_shared_options("two-stage baseline", shared)
    if postprocess not in ("default", "paper"):
        raise ValueError(f"unknown post-processing {postprocess!r}; choose from default, paper")

    from graspsam.training.config import ModelConfig
    from graspsam.training.module import BaselineGraspModel, CheckpointError

    path = Path(path)
    if (path / "config.json").is_file():
        header = json.loads((path / "config.json").read_text())
        if header.get("format") != "graspsam-baseline":
            raise CheckpointError(f"{path} is not a baseline checkpoint")
        cfg = ModelConfig(
            **{k: v for k, v in header["model"].items() if k in ModelConfig.__dataclass_fields__}
        )
        state = load_file(str(path / "model.safetensors"))
    else:
        from graspsam.training.config import TrainConfig
        from graspsam.training.engine import _lists_to_tuples, load_training_checkpoint

        ckpt = load_training_checkpoint(path)
        cfg = TrainConfig.from_dict(_lists_to_tuples(ckpt["graspsam_config"])).model
        state = {k.removeprefix("model."): v for k, v in ckpt["state_dict"].items()}
    size = cfg.baseline_input_size or BASELINE_INPUT_SIZE[cfg.arch]
    net = BaselineGraspModel(
        cfg.arch, modality_channels(cfg.baseline_modality), size, cfg.baseline_channels, cfg.baseline_dropout
    )
    net.load_state_dict(state, strict=True)
    return TwoStageDetector(
        net, cfg.arch, size, cfg.baseline_modality, _load_sam(sam_backbone, sam_checkpoint, sam), device,
        tta=tta,
        decode_kwargs={"angle_smoothing": "angle"} if postprocess == "paper" else None,
    )


def _factory(arch: str):
    def build(checkpoint: str | None = None, **kwargs: Any) -> TwoStageDetector:
        if checkpoint is None:
            raise ValueError(
                f"{arch} needs trained weights: train it with `graspsam train configs/{arch}.yaml` and pass "
                f"the run's export folder as --model (or checkpoint=...); untrained baselines are not scored"
            )
        det = load_baseline(checkpoint, **kwargs)
        if det.arch != arch:
            raise ValueError(f"{checkpoint} holds a {det.arch}, not a {arch}")
        return det

    return build


register_detector("ggcnn")(_factory("ggcnn"))
register_detector("grconvnet")(_factory("grconvnet"))


@register_checkpoint_loader
def _baseline_checkpoint_loader(path: Path, **kwargs: Any) -> TwoStageDetector | None:
    path = Path(path)
    cfg = path / "config.json"
    if cfg.is_file():
        try:
            header = json.loads(cfg.read_text())
        except ValueError:
            return None
        is_baseline = isinstance(header, dict) and header.get("format") == "graspsam-baseline"
        return load_baseline(path, **kwargs) if is_baseline else None
    state = path / "state.json"
    if state.is_file() and (path / "config.yaml").is_file():
        import yaml

        config = yaml.safe_load((path / "config.yaml").read_text()) or {}
        model = config.get("model", {}) if isinstance(config, dict) else {}
        arch = model.get("arch") if isinstance(model, dict) else None
        return load_baseline(path, **kwargs) if arch in BASELINE_INPUT_SIZE else None
    return None
