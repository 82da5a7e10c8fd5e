"""Grasp maps -> ranked grasps and masks in original pixels: the predictor's post-processing.

The recipe follows the official one; by default it is expressed at the map resolution instead of after
a nearest x4 upsampling (the same filter, 4x fewer pixels per side): Gaussian smoothing with sigma
2 / 2 / 1 input pixels on quality / angle / width, local maxima at least 20 input pixels apart with
quality >= 0.2 away from the border, jaw = opening / 2, the angle smoothed through (cos 2θ, sin 2θ).
``PostprocessConfig.preset("paper")`` decodes exactly as the official eval.py does.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from graspsam.inference.results import GraspResult
from graspsam.structures.grasp_maps import decode_grasp_maps
from graspsam.structures.grasps import Grasps
from graspsam.structures.prompts import Prompt

__all__ = ["POSTPROCESS_PRESETS", "PostprocessConfig", "maps_to_results"]


@dataclass(frozen=True)
class PostprocessConfig:
    """Maps -> grasps. Distances in model-input pixels (1024-px frame for the full models)."""

    sigma_quality: float = 2.0
    sigma_angle: float = 2.0
    sigma_width: float = 1.0
    min_distance: float = 20.0
    threshold: float = 0.2
    exclude_border: bool = True
    jaw_ratio: float = 0.5  # jaw = opening * jaw_ratio (official: length / 2)
    # 'map': search peaks on the S/4 output maps with the distances scaled down (fast, the default);
    # 'input': nearest-upsample to the model input first, as the official eval does (slower).
    resolution: str = "map"
    # 'vector': smooth (cos 2θ, sin 2θ) and convert (never averages across the ±90° wrap);
    # 'angle': smooth the angle map itself, as the official eval does.
    angle_smoothing: str = "vector"

    def __post_init__(self) -> None:
        if min(self.sigma_quality, self.sigma_angle, self.sigma_width, self.min_distance) < 0:
            raise ValueError("post-processing sigmas and min_distance must be >= 0")
        if self.resolution not in ("map", "input"):
            raise ValueError(f"resolution must be 'map' or 'input', got {self.resolution!r}")
        if self.angle_smoothing not in ("vector", "angle"):
            raise ValueError(f"angle_smoothing must be 'vector' or 'angle', got {self.angle_smoothing!r}")
        if self.jaw_ratio <= 0:
            raise ValueError(f"jaw_ratio must be > 0, got {self.jaw_ratio}")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> PostprocessConfig:
        """From a mapping of field values (e.g. JSON from ``--model-arg 'postprocess={...}'``); an
        unknown key is an error that names the fields."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"unknown post-processing setting(s) {unknown}; choose from {sorted(names)}")
        return cls(**values)

    @classmethod
    def preset(cls, name: str) -> PostprocessConfig:
        """A named recipe from :data:`POSTPROCESS_PRESETS`; an unknown name is an error naming them."""
        if name not in POSTPROCESS_PRESETS:
            known = ", ".join(POSTPROCESS_PRESETS)
            raise ValueError(f"unknown post-processing {name!r}; choose from {known}")
        return POSTPROCESS_PRESETS[name]


# "default": the recipe at the S/4 map resolution with the angle smoothed as a vector (fast).
# "paper": the official eval.py decoding step for step: nearest x4 upsampling to the model input,
# Gaussian sigma 2 / 2 / 1 px there, the angle map itself smoothed; the same grasps as that code.
POSTPROCESS_PRESETS: dict[str, PostprocessConfig] = {
    "default": PostprocessConfig(),
    "paper": PostprocessConfig(resolution="input", angle_smoothing="angle"),
}


def maps_to_results(
    out: Any, prompts: list[Prompt], top_k: int, *, image: np.ndarray, depth: np.ndarray | None,
    original_size: tuple[int, int], scale: tuple[float, float], img_size: int, width_scale: float,
    config: PostprocessConfig, mask_threshold: float = 0.0, mask_gate: bool = False,
) -> list[GraspResult]:
    """A decoder's output for one image (``GraspOutput``, ``[1, P, S/4, S/4]``) as one
    :class:`GraspResult` per prompt, in original pixels: masks upsampled and cropped as SAM does, grasps
    decoded from the maps by ``config``. ``scale`` = model-input pixels per original pixel (sx, sy)."""
    cfg = config
    h, w = original_size
    sx, sy = scale
    s = img_size
    mask_logits = out.mask[0].float()  # [P, s4, s4]
    s4 = mask_logits.shape[-1]
    px = s / s4  # model-input pixels per map pixel
    # Part of the map that covers the image (MobileSAM pads bottom/right).
    mh = min(s4, int(np.ceil(h * sy / px)))
    mw = min(s4, int(np.ceil(w * sx / px)))

    # Masks in original pixels: upsample the whole map, crop the padding (SAM's postprocess).
    full_h, full_w = round(s4 * px / sy), round(s4 * px / sx)
    up = F.interpolate(mask_logits[:, None], size=(full_h, full_w), mode="bilinear", align_corners=False)
    masks = (up[:, 0, :h, :w] > mask_threshold).cpu().numpy()
    probs = torch.sigmoid(mask_logits[:, :mh, :mw]).cpu().numpy()

    def crop(t: torch.Tensor) -> torch.Tensor:
        return t[0, :, :mh, :mw].float()

    maps = {k: crop(getattr(out, k)) for k in ("quality", "angle_cos", "angle_sin", "width")}
    if mask_gate:
        maps["quality"] = maps["quality"] * (mask_logits[:, :mh, :mw] > mask_threshold)
    # The recipe's distances are in the official 1024-px input frame; ``unit`` converts them to the
    # pixels the peaks are searched in (map pixels, or model-input pixels for resolution='input').
    if cfg.resolution == "input":
        # Only quality is blurred and searched at the input resolution; the angle and width maps
        # are read around the peaks only, straight from the map pixels (``map_step``).
        f = int(px)
        quality_grid = maps["quality"].repeat_interleave(f, 1).repeat_interleave(f, 2)
        step, unit, map_step = 1.0, s / 1024.0, f
    else:
        quality_grid, step, unit, map_step = maps["quality"], px, s / 1024.0 / px, 1
    found = decode_grasp_maps(
        quality_grid,
        maps["angle_cos"],
        maps["angle_sin"],
        maps["width"],
        map_step=map_step,
        width_scale=width_scale,
        top_k=top_k,
        stride=step,
        sigma_quality=cfg.sigma_quality * unit,
        sigma_angle=cfg.sigma_angle * unit,
        sigma_width=cfg.sigma_width * unit,
        min_distance=max(1, round(cfg.min_distance * unit)),
        threshold=cfg.threshold,
        exclude_border=cfg.exclude_border,
        angle_smoothing=cfg.angle_smoothing,
    )
    angle = (0.5 * torch.atan2(maps["angle_sin"], maps["angle_cos"])).cpu().numpy()
    quality = maps["quality"].cpu().numpy()
    width = (maps["width"] * width_scale / sx).cpu().numpy()  # original px (x)
    results = []
    for j, prompt in enumerate(prompts):
        g = found[j]
        if cfg.jaw_ratio != 0.5 and len(g):
            g = Grasps(g.center, g.angle, g.width, g.width * cfg.jaw_ratio, g.quality)
        pj = probs[j]
        results.append(
            GraspResult(
                grasps=_grasps_to_original(g, sx, sy),
                mask=masks[j],
                image_size=(h, w),
                mask_score=float(pj[pj > 0.5].mean()) if (pj > 0.5).any() else 0.0,
                maps={"quality": quality[j], "angle": angle[j], "width": width[j]},
                maps_scale=(px / sx, px / sy),
                prompt=prompt,
                image=image,
                depth=depth,
            )
        )
    return results


def _grasps_to_original(g: Grasps, sx: float, sy: float) -> Grasps:
    if len(g) == 0:
        return g
    return g.translated(0.5, 0.5).scaled(1 / sx, 1 / sy).translated(-0.5, -0.5)
