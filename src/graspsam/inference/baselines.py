"""The paper's two-stage baselines as detectors: SAM segments the prompted object, then GG-CNN or
GR-ConvNet predicts grasps on the masked image (Table I, marked *).

Detector names ``ggcnn`` and ``grconvnet`` (``build_detector("ggcnn", checkpoint=DIR)``), and a
checkpoint loader so ``graspsam eval --model runs/x/export`` works for a trained baseline. The grasp
networks and their input are in :mod:`graspsam.modeling.baselines`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from graspsam.inference.detector import GraspPrediction, GroundTruth, check_shared_options
from graspsam.modeling.backbones import build_sam, resolve_sam_checkpoint
from graspsam.modeling.baselines import MAP_FIELDS, baseline_input, load_baseline_net
from graspsam.structures.dihedral import DIHEDRAL, apply_dihedral, undo_dihedral_maps
from graspsam.structures.grasp_maps import decode_grasp_maps
from graspsam.structures.grasps import Grasps
from graspsam.structures.prompts import Prompt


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
    check_shared_options("two-stage baseline", shared)
    if postprocess not in ("default", "paper"):
        raise ValueError(f"unknown post-processing {postprocess!r}; choose from default, paper")
    net, settings = load_baseline_net(path)
    size = settings["baseline_input_size"]
    return TwoStageDetector(
        net, settings["arch"], size, settings["baseline_modality"],
        _load_sam(sam_backbone, sam_checkpoint, sam), device,
        tta=tta,
        decode_kwargs={"angle_smoothing": "angle"} if postprocess == "paper" else None,
    )


def _factory(arch: str) -> Any:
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


build_ggcnn_detector = _factory("ggcnn")
build_grconvnet_detector = _factory("grconvnet")


def load_baseline_detector(path: Path, **kwargs: Any) -> TwoStageDetector | None:
    """The trained baseline at ``path`` as a detector, or None when the folder is not a baseline's."""
    path = Path(path)
    cfg = path / "config.json"
    if cfg.is_file():
        try:
            header = json.loads(cfg.read_text())
        except ValueError:
            return None
        is_baseline = isinstance(header, dict) and header.get("format") == "graspsam-baseline"
        return load_baseline(path, **kwargs) if is_baseline else None
    if (path / "state.json").is_file() and (path / "config.yaml").is_file():
        import yaml

        config = yaml.safe_load((path / "config.yaml").read_text()) or {}
        model = config.get("model", {}) if isinstance(config, dict) else {}
        arch = model.get("arch") if isinstance(model, dict) else None
        return load_baseline(path, **kwargs) if arch in ("ggcnn", "grconvnet") else None
    return None
