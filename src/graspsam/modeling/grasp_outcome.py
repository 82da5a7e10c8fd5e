"""A learned grasp-outcome model: will this parallel-jaw grasp lift the target?

A small CNN in the spirit of Dex-Net's GQ-CNN, trained on the simulator's trials (the successes *and*
the failures the annotator records, :mod:`graspsam.training.grasp_outcome`). GraspSAM's grasp maps are
trained on successful rectangles only; this model sees what made the failed ones fail (a finger pad
on a neighbour's edge, a grasp across two objects, an opening too narrow for the object's height), so
it ranks candidate grasps by their chance of a physical lift (:mod:`graspsam.inference.reranker`).

Its input is a grasp-aligned crop of the depth image (:func:`grasp_crops`), a square of
``crop_size_m`` metres around the grasp centre, resampled to ``cells`` x ``cells`` with the closing
axis along the crop's x axis, four channels:

0. height above the surface at the grasp centre, in units of ``height_scale_m``, clipped to +-3;
1. the target's mask (the object the grasp is meant to lift);
2. the two finger pads' footprints at the grasp's opening;
3. the closing region between the pads;
4. with ``prompt_channel``: the prompt's positive clicks (a box: its centre), Gaussians of
   ``prompt_sigma_m``. A predicted mask can spread onto a neighbour; the clicks say which part the
   user meant, and a model trained with such masks (``training.grasp_outcome``) learns to use them.

Because the crop is metric (the depth and the focal length fix the pixels per metre), one model
serves any image size and camera distance. The gripper it was trained for (opening, finger size,
grasp depth) is part of its config, and a file carries its config in the safetensors header.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn import functional as F

from graspsam.structures.grasps import Grasps
from graspsam.utils.config import check_keys

from .weights import CheckpointError, read_safetensors_metadata

__all__ = [
    "DEFAULT_OUTCOME_MODEL",
    "GraspOutcomeConfig",
    "GraspOutcomeNet",
    "fingers_blocked",
    "grasp_crops",
    "load_grasp_outcome",
    "prompt_points",
    "save_grasp_outcome",
]

DEFAULT_OUTCOME_MODEL = "grasp_outcome_default"
HEADER_KEY = "graspsam_outcome"
BASE_CHANNELS = 4
HEIGHT_CLIP = 3.0


@dataclass(frozen=True)
class GraspOutcomeConfig:
    crop_size_m: float = 0.20
    cells: int = 48
    width: int = 32  # channels of the first convolution
    height_scale_m: float = 0.05
    # The gripper the model was trained for (graspsam.sim.gripper's defaults).
    max_opening: float = 0.14
    finger_width: float = 0.024  # across the closing axis
    finger_thickness: float = 0.012  # along the closing axis
    grasp_depth: float = 0.045  # fingertips this far below the surface at the grasp centre ...
    floor_clearance: float = 0.006  # ... but at least this far above the table
    finger_tolerance: float = 0.03  # a pad may land this far above the fingertips' goal
    prompt_channel: bool = False
    prompt_sigma_m: float = 0.01

    @property
    def channels(self) -> int:
        return BASE_CHANNELS + int(self.prompt_channel)

    def __post_init__(self) -> None:
        if self.cells < 8 or self.cells % 8:
            raise ValueError(f"cells must be a multiple of 8 and >= 8, got {self.cells}")
        for name in ("crop_size_m", "height_scale_m", "max_opening", "finger_width", "finger_thickness",
                     "prompt_sigma_m"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.width < 1:
            raise ValueError(f"width must be >= 1, got {self.width}")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> GraspOutcomeConfig:
        check_keys(cls, values, "grasp-outcome config")
        return cls(**values)


def _check_inputs(depth: np.ndarray, mask: np.ndarray, focal: float) -> None:
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        shape = getattr(depth, "shape", type(depth).__name__)
        raise ValueError(f"depth must be an (H, W) array in metres, got {shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth must be float metres, got dtype {depth.dtype} "
                         "(convert millimetres: depth / 1000)")
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if not len(valid):
        raise ValueError("depth has no valid (finite, > 0) value")
    if float(np.median(valid)) > 20.0:
        raise ValueError(f"depth median is {float(np.median(valid)):.1f}: expected metres, this looks like "
                         "millimetres (divide by 1000)")
    if np.asarray(mask).shape != depth.shape:
        raise ValueError(f"mask shape {np.asarray(mask).shape} does not match the depth {depth.shape}")
    if not np.isfinite(focal) or focal <= 0:
        raise ValueError(f"focal length must be > 0 pixels, got {focal}")


def prompt_points(prompt: Any) -> np.ndarray:
    """(K, 2) pixels the prompt marks on its object: the positive clicks, else the box's centre."""
    coords = getattr(prompt, "point_coords", None)
    labels = getattr(prompt, "point_labels", None)
    if coords is not None and len(coords):
        coords = np.asarray(coords, dtype=np.float64).reshape(-1, 2)
        keep = np.ones(len(coords), bool) if labels is None else np.asarray(labels).reshape(-1) == 1
        if keep.any():
            return coords[keep]
    box = getattr(prompt, "box", None)
    if box is not None:
        x0, y0, x1, y1 = np.asarray(box, dtype=np.float64).reshape(4)
        return np.array([[(x0 + x1) / 2, (y0 + y1) / 2]])
    raise ValueError("the outcome model reads the prompt: give positive clicks or a box")


def grasp_crops(depth: np.ndarray, mask: np.ndarray, grasps: Grasps, focal: float,
                config: GraspOutcomeConfig | None = None, points: np.ndarray | None = None) -> torch.Tensor:
    """The model's input for each grasp: ``[N, channels, cells, cells]`` float32 (module docstring).

    ``depth``: (H, W) metres along the optical axis (invalid: NaN, inf or <= 0); ``mask``: (H, W) the
    target; ``grasps``: image pixels; ``focal``: the camera's focal length in pixels (fx);
    ``points``: (K, 2) pixels of the prompt (:func:`prompt_points`), needed with ``prompt_channel``.
    """
    cfg = config or GraspOutcomeConfig()
    _check_inputs(depth, mask, focal)
    if cfg.prompt_channel and (points is None or not len(points)):
        raise ValueError("this outcome model reads the prompt: pass its points (prompt_points(prompt))")
    n, cells = len(grasps), cfg.cells
    if n == 0:
        return torch.zeros((0, cfg.channels, cells, cells))
    h, w = depth.shape
    valid = np.isfinite(depth) & (depth > 0)
    # A missing reading is treated as the farthest surface seen: no obstacle for the fingers.
    d = np.where(valid, depth, depth[valid].max()).astype(np.float32)
    image = torch.from_numpy(np.stack([d, np.asarray(mask, dtype=np.float32)]))[None]
    cx, cy = grasps.center[:, 0], grasps.center[:, 1]
    d_center = d[np.clip(cy.astype(int), 0, h - 1), np.clip(cx.astype(int), 0, w - 1)]
    px_per_m = focal / np.maximum(d_center, 1e-3)
    half = cfg.crop_size_m / 2 * px_per_m
    ca, sa = np.cos(grasps.angle), np.sin(grasps.angle)
    # Crop coordinates (u, v) in [-1, 1], u along the closing axis, whose image direction is
    # (cos a, -sin a) with y down: pixel = centre + half * (u * (ca, -sa) + v * (sa, ca)).
    theta = np.zeros((n, 2, 3), dtype=np.float32)
    theta[:, 0] = np.stack([half * ca, half * sa, cx], 1) * (2.0 / w)
    theta[:, 1] = np.stack([-half * sa, half * ca, cy], 1) * (2.0 / h)
    theta[:, 0, 2] -= 1.0
    theta[:, 1, 2] -= 1.0
    grid = F.affine_grid(torch.from_numpy(theta), [n, 2, cells, cells], align_corners=False)
    crop = F.grid_sample(image.expand(n, -1, -1, -1), grid, mode="bilinear", padding_mode="border",
                         align_corners=False)
    depth_crop, mask_crop = crop[:, 0], crop[:, 1]
    c = cells // 2
    surface = depth_crop[:, c - 1:c + 1, c - 1:c + 1].amin(dim=(1, 2))  # the top surface at the centre
    height = ((surface[:, None, None] - depth_crop) / cfg.height_scale_m).clamp(-HEIGHT_CLIP, HEIGHT_CLIP)
    pos = (torch.arange(cells, dtype=torch.float32) + 0.5) / cells * cfg.crop_size_m - cfg.crop_size_m / 2
    x, y = pos[None, None, :], pos[None, :, None]
    opening = torch.from_numpy(np.minimum(grasps.width / px_per_m, cfg.max_opening).astype(np.float32))
    opening = opening[:, None, None]
    across = y.abs() < cfg.finger_width / 2
    pad_x = opening / 2 + cfg.finger_thickness / 2
    pads = (((x - pad_x).abs() < cfg.finger_thickness / 2) | ((x + pad_x).abs() < cfg.finger_thickness / 2))
    between = (x.abs() < opening / 2) & across
    channels = [height, mask_crop, (pads & across).float(), between.float()]
    if cfg.prompt_channel:
        # Each point's offset from the grasp centre in metres, in the crop's (along, across) axes.
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        dx = (pts[None, :, 0] - cx[:, None]) / px_per_m[:, None]
        dy = (pts[None, :, 1] - cy[:, None]) / px_per_m[:, None]
        along = torch.from_numpy((dx * ca[:, None] - dy * sa[:, None]).astype(np.float32))
        across_m = torch.from_numpy((dx * sa[:, None] + dy * ca[:, None]).astype(np.float32))
        gx = torch.exp(-0.5 * ((pos[None, None, :] - along[:, :, None]) / cfg.prompt_sigma_m) ** 2)
        gy = torch.exp(-0.5 * ((pos[None, None, :] - across_m[:, :, None]) / cfg.prompt_sigma_m) ** 2)
        channels.append(torch.einsum("nky,nkx->nyx", gy, gx).clamp(max=1.0))
    return torch.stack(channels, 1)


def fingers_blocked(crops: torch.Tensor, config: GraspOutcomeConfig | None = None) -> torch.Tensor:
    """``[N]`` bool: a finger pad would land on something.

    The simulator annotator's pre-check, in the crop: the fingertips go ``grasp_depth`` below the
    centre's surface (no lower than ``floor_clearance`` above the table, taken as the farthest surface
    in the crop); a pad whose footprint holds a surface more than ``finger_tolerance`` above that goal
    is blocked. The outcome model never saw such grasps (the annotator skips them), so they are
    rejected before it scores.
    """
    cfg = config or GraspOutcomeConfig()
    if len(crops) == 0:
        return torch.zeros(0, dtype=torch.bool)
    height = crops[:, 0] * cfg.height_scale_m  # metres above the centre's surface
    floor = height.flatten(1).amin(1)
    tip = torch.maximum(torch.full_like(floor, -cfg.grasp_depth), floor + cfg.floor_clearance)
    pads = crops[:, 2] > 0.5
    under = torch.where(pads, height, torch.full_like(height, -torch.inf)).flatten(1).amax(1)
    return under > tip + cfg.finger_tolerance


class GraspOutcomeNet(nn.Module):
    """Grasp-aligned crop -> logit of the trial's success (``predict_proba`` for probabilities)."""

    def __init__(self, config: GraspOutcomeConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or GraspOutcomeConfig()
        c = cfg.width

        def block(cin: int, cout: int, k: int, pool: bool) -> list[nn.Module]:
            layers: list[nn.Module] = [nn.Conv2d(cin, cout, k, padding=k // 2), nn.BatchNorm2d(cout),
                                       nn.ReLU()]
            return [*layers, nn.MaxPool2d(2)] if pool else layers

        self.features = nn.Sequential(*block(cfg.channels, c, 5, True), *block(c, 2 * c, 3, True),
                                      *block(2 * c, 2 * c, 3, True), *block(2 * c, 4 * c, 3, False))
        side = cfg.cells // 8
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(4 * c * side * side, 128), nn.ReLU(),
                                  nn.Dropout(0.3), nn.Linear(128, 1))

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        shape = (self.config.channels, self.config.cells, self.config.cells)
        if crops.ndim != 4 or crops.shape[1:] != shape:
            raise ValueError(f"expected crops [N, {', '.join(map(str, shape))}], "
                             f"got {tuple(crops.shape)}")
        return self.head(self.features(crops)).squeeze(1)

    @torch.no_grad()
    def predict_proba(self, crops: torch.Tensor, batch_size: int = 512) -> np.ndarray:
        """Success probability per crop (eval mode)."""
        self.eval()
        device = next(self.parameters()).device
        out = [torch.sigmoid(self(crops[i:i + batch_size].to(device).float())).cpu()
               for i in range(0, len(crops), batch_size)]
        return torch.cat(out).numpy() if out else np.zeros(0, dtype=np.float32)


def save_grasp_outcome(model: GraspOutcomeNet, path: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """One safetensors file whose header carries the config (and ``extra``, e.g. training facts)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"format": HEADER_KEY, "config": asdict(model.config), **(extra or {})}
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(path), metadata={HEADER_KEY: json.dumps(header)})
    return path


def bundled_outcome_path(name: str = DEFAULT_OUTCOME_MODEL) -> Path:
    from graspsam.modeling.registry import weights_dir

    return weights_dir() / "outcome" / f"{name}.safetensors"


def load_grasp_outcome(spec: str | Path = DEFAULT_OUTCOME_MODEL,
                       device: str | torch.device = "cpu") -> GraspOutcomeNet:
    """A grasp-outcome model from a bundled name or a file written by :func:`save_grasp_outcome`."""
    path = Path(spec)
    if not path.suffix:
        bundled = bundled_outcome_path(str(spec))
        if not bundled.is_file():
            raise CheckpointError(
                f"no bundled grasp-outcome model {str(spec)!r} (looked for {bundled}); pass a .safetensors "
                "file written by graspsam.training.grasp_outcome, or train one with "
                "`python scripts/default_model.py outcome`")
        path = bundled
    if not path.is_file():
        raise CheckpointError(f"grasp-outcome model not found: {path}")
    meta = read_safetensors_metadata(path)
    if HEADER_KEY not in meta:
        raise CheckpointError(f"{path} is not a grasp-outcome model (no {HEADER_KEY!r} header)")
    header = json.loads(meta[HEADER_KEY])
    model = GraspOutcomeNet(GraspOutcomeConfig.from_dict(header["config"]))
    state = load_file(str(path))
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{path} does not match its config: missing {sorted(missing)[:3]}, "
                              f"unexpected {sorted(unexpected)[:3]}")
    model.header = header  # training facts recorded with the weights
    return model.to(device).eval()
