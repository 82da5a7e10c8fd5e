"""The paper's two-stage baselines' grasp networks and their input, shared by training and inference.

GG-CNN and GR-ConvNet (re-implemented from their papers, :mod:`.ggcnn`, :mod:`.grconvnet`) see the
image with everything outside the object's mask set to 0 (:func:`baseline_input`): the two-stage
protocol of the paper's Table I, where SAM segments the prompted object first. Input, training and
inference alike: the masked image stretched to ``s x s`` (GG-CNN 300, GR-ConvNet 224), RGB scaled to
[0, 1] minus its mean (GR-ConvNet's normalisation), depth with NaN filled, minus its mean, clipped to
[-1, 1] (GG-CNN's). Width targets are opening / (s / 2), the GR-ConvNet convention.

Saved baselines (:func:`load_baseline_net`): a ``graspsam export`` folder (``config.json`` with format
``graspsam-baseline`` + ``model.safetensors``) or a training checkpoint folder (``config.yaml`` +
``model.safetensors``).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image
from torch import nn

from graspsam.modeling.serialization import CheckpointError

from .ggcnn import GGCNN
from .grconvnet import GRConvNet

BASELINE_INPUT_SIZE = {"ggcnn": 300, "grconvnet": 224}
MAP_FIELDS = ("quality", "angle_cos", "angle_sin", "width")  # what the grasp networks predict
_CHANNELS = {"rgb": 3, "depth": 1, "rgbd": 4}


def modality_channels(modality: str) -> int:
    if modality not in _CHANNELS:
        raise ValueError(f"baseline modality must be rgb, depth or rgbd, got {modality!r}")
    return _CHANNELS[modality]


def resize_square(array: np.ndarray, size: int, resample: int) -> np.ndarray:
    """``array`` (H, W[, C]) stretched to ``size x size`` with PIL's ``resample`` filter."""
    return np.asarray(Image.fromarray(array).resize((size, size), resample))


def baseline_input(
    image: np.ndarray, mask: np.ndarray, depth: np.ndarray | None, size: int, modality: str
) -> np.ndarray:
    """``(C, size, size)`` float32: the masked, stretched, normalised network input."""
    mask = np.asarray(mask, bool)
    chans = []
    if modality in ("rgb", "rgbd"):
        rgb = np.where(mask[..., None], image, 0).astype(np.uint8)
        rgb = resize_square(rgb, size, Image.BILINEAR).astype(np.float32) / 255.0
        chans += list((rgb - rgb.mean()).transpose(2, 0, 1))
    if modality in ("depth", "rgbd"):
        if depth is None:
            raise ValueError(f"baseline modality {modality!r} needs depth, but the sample has none")
        d = np.asarray(depth, np.float32).copy()
        valid = np.isfinite(d)
        d[~valid] = np.median(d[valid]) if valid.any() else 0.0  # holes: the median, not 0 m
        d = np.where(mask, d, d[mask].max() if mask.any() else 0.0).astype(np.float32)
        d = resize_square(d, size, Image.BILINEAR)
        chans.append(np.clip(d - d.mean(), -1.0, 1.0))
    return np.stack(chans).astype(np.float32)


@dataclasses.dataclass
class MapOutput:
    """Grasp maps without a mask (the baselines): the fields of ``GraspOutput``, ``[B, P, h, w]``."""

    quality: torch.Tensor
    angle_cos: torch.Tensor
    angle_sin: torch.Tensor
    width: torch.Tensor
    mask: torch.Tensor | None = None


class BaselineGraspModel(nn.Module):
    """A GG-CNN / GR-ConvNet wrapped to the GraspSAM call: ``forward(images) -> MapOutput``.

    ``images`` are the masked inputs ``[B, C, s, s]`` built by
    :func:`baseline_input` (the two-stage protocol: the object's
    mask blanks the rest of the scene). Outputs are resized to ``map_size`` when the network's native
    output differs (GG-CNN is exact only at 300 px).
    """

    def __init__(
        self, arch: str, in_channels: int, input_size: int, channels: int = 32, dropout: float = 0.0
    ) -> None:
        super().__init__()
        if arch == "ggcnn":
            self.net: nn.Module = GGCNN(in_channels)
        elif arch == "grconvnet":
            self.net = GRConvNet(in_channels, channels, dropout)
        else:
            raise ValueError(f"unknown baseline {arch!r}; use ggcnn or grconvnet")
        self.arch = arch
        self.in_channels = in_channels
        self.input_size = input_size

    def forward(
        self, images: torch.Tensor, point_coords: Any = None, point_labels: Any = None, boxes: Any = None
    ) -> MapOutput:
        if images.ndim != 4 or images.shape[1] != self.in_channels:
            raise ValueError(
                f"{self.arch} expects [B, {self.in_channels}, H, W] inputs, got {tuple(images.shape)}"
            )
        size = images.shape[-2:]
        if images.device.type == "cpu":
            # oneDNN's CPU convolutions run NHWC faster; the weights stay NCHW (checkpoints unchanged).
            # Training step, batch 8, 2 threads: GG-CNN 0.60 -> 0.40 s, GR-ConvNet 2.8 -> 2.4 s.
            images = images.contiguous(memory_format=torch.channels_last)
        maps = []
        for m in self.net(images):
            if m.shape[-2:] != size:
                m = nn.functional.interpolate(m, size=size, mode="bilinear", align_corners=False)
            maps.append(m)  # [B, 1, s, s]: one prompt per masked image
        return MapOutput(*maps)


def load_baseline_net(path: str | Path) -> tuple[BaselineGraspModel, dict[str, Any]]:
    """A saved baseline's network (eval mode) and its model settings (``arch``,
    ``baseline_modality``, ``baseline_input_size``, ...), from an export or a training checkpoint."""
    from safetensors.torch import load_file

    path = Path(path)
    if (path / "config.json").is_file():
        header = json.loads((path / "config.json").read_text())
        if not isinstance(header, dict) or header.get("format") != "graspsam-baseline":
            raise CheckpointError(f"{path} is not a baseline checkpoint")
        settings = header.get("model")
        weights = path / "model.safetensors"
        prefix = ""
    elif (path / "config.yaml").is_file() and (path / "model.safetensors").is_file():
        import yaml

        config = yaml.safe_load((path / "config.yaml").read_text())
        settings = config.get("model") if isinstance(config, dict) else None
        weights = path / "model.safetensors"
        prefix = "model."  # the training module's attribute
    else:
        raise CheckpointError(f"{path} is neither a baseline export (config.json) nor a training "
                              "checkpoint (config.yaml + model.safetensors)")
    if not isinstance(settings, dict) or settings.get("arch") not in BASELINE_INPUT_SIZE:
        raise CheckpointError(f"{path}: its model settings name no baseline (ggcnn or grconvnet)")
    if not weights.is_file():
        raise CheckpointError(f"{path}: {weights.name} is missing")
    arch = settings["arch"]
    modality = settings.get("baseline_modality", "rgb")
    size = settings.get("baseline_input_size") or BASELINE_INPUT_SIZE[arch]
    net = BaselineGraspModel(arch, modality_channels(modality), size,
                             settings.get("baseline_channels", 32), settings.get("baseline_dropout", 0.0))
    state = {k.removeprefix(prefix): v for k, v in load_file(str(weights)).items()}
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: the weights do not fit a {arch}: {exc}") from None
    return net.eval(), {**settings, "arch": arch, "baseline_modality": modality, "baseline_input_size": size}
