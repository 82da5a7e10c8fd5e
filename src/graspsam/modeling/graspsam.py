"""GraspSAM: a frozen SAM with an image-encoder adapter and a grasp decoder (Noh et al., ICRA 2025).

Build one by name::

    model = build_graspsam("graspsam_efficient_sam_vitt_rein", sam_checkpoint="efficient_sam_vitt.pt")
    feats = model.encode_image(images)                    # [B, 3, S, S], preprocessed, once per image
    out = model.decode(feats, point_coords, point_labels)  # [B, P, N, 2], [B, P, N]: P prompts per image
    out.quality                                            # [B, P, S/4, S/4]

Prompt conventions (``decode``/``forward``), coordinates in model-input pixels (after
``sam.preprocess``'s transform), SAM's vocabulary:

* ``point_coords [B, P, N, 2]`` as (x, y); ``point_labels [B, P, N]``: 1 = foreground,
  0 = background, -1 = padding (lets prompts of one batch have different point counts).
* ``boxes [B, P, 4]`` XYXY. Points and a box together form one mixed prompt. Either every prompt
  of a call has a box or none has.

Everything of SAM is frozen (``requires_grad=False``, and kept in eval mode by :meth:`GraspSAM.train`
so TinyViT's BatchNorm statistics never move). Only ``adapter.*`` and ``decoder.*`` train, from the
moment the model is built.

State-dict layout: ``sam.<official SAM keys>``, ``adapter.<...>``, ``decoder.<...>``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from graspsam.modeling.prompt_encoder import labelled_prompts
from graspsam.utils.config import RemovedKeys, check_keys, drop_removed_keys, is_number

from .adapters import ADAPTER_KINDS, EncoderAdapter, block_width, build_adapter, encoder_block_groups
from .fast_paths import fast_paths_enabled
from .grasp_decoder import GraspDecoder

__all__ = [
    "GraspOutput",
    "GraspSAM",
    "GraspSAMConfig",
    "ImageFeatures",
    "build_graspsam_from_config",
]

OUTPUT_FIELDS = ("mask", "quality", "angle_cos", "angle_sin", "width")


# The largest sizes a configuration may ask for (the paper: 100 Rein tokens of rank 16, a 128-wide
# fusion); far above any useful model, far below what would exhaust memory.
_SIZE_LIMITS = {"rein_rank": 1024, "rein_tokens": 4096, "lora_rank": 1024, "fusion_dim": 4096}

# Decoder and object-zoom options of earlier versions (not the paper's). Saved configs, the bundled
# model's included, carry their keys at the values that turned them off.
REMOVED_CONFIG_KEYS: RemovedKeys = {
    "early_strides": (lambda v: isinstance(v, (list, tuple)) and list(v) == [16], "[16]"),
    "angle_bins": (lambda v: is_number(v, 0), "0"),
    "angle_quality": (lambda v: v is False, "false"),
    "mask_shape": (lambda v: v is False, "false"),
    "zoom": (lambda v: is_number(v, 0), "0"),
    "zoom_min_side": (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
}


@dataclass
class GraspSAMConfig:
    """Everything needed to rebuild a GraspSAM model (stored as ``config.json`` beside its weights).

    ``width_scale``: predicted ``width`` = opening in input pixels / ``width_scale``; ``None`` at
    build time means ``img_size / 2`` (512 at 1024, as in the official code). ``img_size`` is filled
    in from the backbone. ``fusion_dim`` is the middle width of the early-feature upsamplers.
    ``sam_overrides`` go to ``build_sam`` (used by the tiny test configurations).
    Keys of removed options that saved configs carry (:data:`REMOVED_CONFIG_KEYS`) are read when
    they hold their off value and refused otherwise.
    """

    backbone: str = "efficient_sam_vitt"
    adapter: str = "rein"
    rein_variant: str = "auto"
    rein_rank: int = 16
    rein_tokens: int = 100
    lora_rank: int = 4
    lora_alpha: float = 4.0
    fusion_dim: int = 128
    width_scale: float | None = None
    img_size: int | None = None
    sam_overrides: dict[str, Any] = field(default_factory=dict)
    name: str | None = None

    def __post_init__(self) -> None:
        if self.adapter not in ADAPTER_KINDS:
            raise ValueError(f"adapter must be one of {ADAPTER_KINDS}, got {self.adapter!r}")
        if self.width_scale is not None and not self.width_scale > 0:
            raise ValueError(f"width_scale must be > 0, got {self.width_scale}")
        for key, most in _SIZE_LIMITS.items():
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{key} must be a positive integer, got {value!r}")
            # Checked before anything is built: a mistyped size would otherwise allocate (or try to)
            # gigabytes before failing.
            if value > most:
                raise ValueError(f"{key} is {value}; at most {most} is supported")
        if self.img_size is not None and not (isinstance(self.img_size, int) and 16 <= self.img_size <= 4096):
            raise ValueError(f"img_size must be an integer in [16, 4096], got {self.img_size!r}")
        if not isinstance(self.sam_overrides, dict):
            raise ValueError(f"sam_overrides must be a mapping, got {type(self.sam_overrides).__name__}")
        stack: list[Any] = [self.sam_overrides]
        while stack:
            item = stack.pop()
            if isinstance(item, dict):
                stack.extend(item.values())
            elif isinstance(item, (list, tuple)):
                stack.extend(item)
            elif isinstance(item, (int, float)) and not isinstance(item, bool) and abs(item) > 100_000:
                raise ValueError(f"sam_overrides holds the size {item}; sizes above 100000 are refused")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GraspSAMConfig:
        if isinstance(data, dict):
            data = drop_removed_keys(data, REMOVED_CONFIG_KEYS, "GraspSAMConfig")
        check_keys(cls, data, "GraspSAMConfig")
        return cls(**data)

    def replace(self, **overrides: Any) -> GraspSAMConfig:
        return GraspSAMConfig.from_dict({**self.to_dict(), **overrides})


@dataclass
class ImageFeatures:
    """What the decoder needs from an image, computed once and shared by all its prompts.

    ``embedding [B, 256, S/16, S/16]``; ``interm``: ``[interm[0]]``, the encoder's early feature that
    the G.S. block fuses, channels-last ``[B, S/16, S/16, Cv]`` (the encoder's other intermediate
    features are not kept);
    ``mask_features``/``grasp_features [B, 32, S/4, S/4]``: the prompt-independent half of the G.S.
    block.
    """

    embedding: torch.Tensor
    interm: list[torch.Tensor]
    mask_features: torch.Tensor
    grasp_features: torch.Tensor

    @property
    def batch_size(self) -> int:
        return self.embedding.shape[0]

@dataclass
class GraspOutput:
    """Model outputs, each ``[B, P, S/4, S/4]``: mask logits, quality (>= 0), cos 2θ, sin 2θ, and
    width (opening / ``width_scale``, >= 0)."""

    mask: torch.Tensor
    quality: torch.Tensor
    angle_cos: torch.Tensor
    angle_sin: torch.Tensor
    width: torch.Tensor

    def as_dict(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in OUTPUT_FIELDS}

    def angle(self) -> torch.Tensor:
        """Grasp angle in radians, in [-pi/2, pi/2] (from the doubled-angle encoding)."""
        return 0.5 * torch.atan2(self.angle_sin, self.angle_cos)


def early_feature_dim(sam: nn.Module) -> int:
    """Channels ``Cv`` of the early feature, read from the module structure (no forward pass)."""
    encoder = sam.image_encoder
    declared = getattr(encoder, "interm_dim", None)
    if isinstance(declared, int):
        return declared
    groups = encoder_block_groups(encoder, sam.family)
    if sam.family == "efficient_sam":
        return block_width(groups[0][0][1])  # block-0 output
    # MobileSAM: interm[0] is stage 1 after its PatchMerging, i.e. the input width of stage 2.
    if len(groups) < 2:
        raise ValueError("MobileSAM encoder needs at least two attention stages for the early feature")
    return block_width(groups[1][0][1])


class GraspSAM(nn.Module):
    """Frozen SAM + adapter + :class:`GraspDecoder`. See the module docstring for conventions."""

    def __init__(self, sam: nn.Module, config: GraspSAMConfig) -> None:
        super().__init__()
        for attr in ("image_encoder", "prompt_encoder", "mask_decoder", "img_size", "family"):
            if not hasattr(sam, attr):
                raise TypeError(f"GraspSAM needs a Sam with '{attr}', got {type(sam).__name__}")
        img_size = int(sam.img_size)
        if config.img_size is not None and config.img_size != img_size:
            raise ValueError(f"config img_size {config.img_size} != backbone img_size {img_size}")
        width_scale = config.width_scale if config.width_scale is not None else img_size / 2
        self.config = config.replace(img_size=img_size, width_scale=float(width_scale))

        self.sam = sam
        sam.requires_grad_(False)
        sam.eval()
        self.adapter: EncoderAdapter | None = build_adapter(
            config.adapter,
            sam.image_encoder,
            sam.family,
            rein_variant=config.rein_variant,
            rein_rank=config.rein_rank,
            rein_tokens=config.rein_tokens,
            lora_rank=config.lora_rank,
            lora_alpha=config.lora_alpha,
        )
        transformer_dim = sam.mask_decoder.iou_token.weight.shape[1]
        self.decoder = GraspDecoder(early_feature_dim(sam), config.fusion_dim, transformer_dim)

        self.sam_source: str | None = None  # set by the builders: where SAM's weights came from
        # An early feature the encoder does not return is taken by a hook, only while encode_backbone
        # runs (direct encoder calls keep nothing alive).
        self._captured: torch.Tensor | None = None
        self._capturing = False
        self._hooked = sam.family == "efficient_sam" and self.adapter is not None
        if self._hooked:
            # EfficientSAM: the official code records interm[0] before block 0's adapter runs, so the
            # early feature is the frozen block-0 output. A hook placed ahead of the adapter's keeps that.
            sam.image_encoder.blocks[0].register_forward_hook(self._capture_block0, prepend=True)

    def _capture_block0(self, module: nn.Module, inputs: Any, output: torch.Tensor) -> None:
        if self._capturing:
            self._captured = output

    # -- properties ---------------------------------------------------------------------------
    @property
    def img_size(self) -> int:
        return int(self.config.img_size)  # type: ignore[arg-type]

    @property
    def output_size(self) -> int:
        return self.img_size // 4

    @property
    def family(self) -> str:
        return self.sam.family

    @property
    def width_scale(self) -> float:
        return float(self.config.width_scale)  # type: ignore[arg-type]

    def preprocess(self, image: np.ndarray) -> tuple[torch.Tensor, Any]:
        """``sam.preprocess``: HWC uint8 RGB -> (``[1, 3, S, S]`` tensor, coordinate ``Transform``)."""
        return self.sam.preprocess(image)

    def train(self, mode: bool = True) -> GraspSAM:
        super().train(mode)
        # Frozen means frozen: BatchNorm statistics and any dropout of SAM stay in inference mode.
        self.sam.eval()
        return self

    def trainable_parameters(self) -> list[tuple[str, nn.Parameter]]:
        return [(n, p) for n, p in self.named_parameters() if p.requires_grad]

    # -- forward ------------------------------------------------------------------------------
    def encode_backbone(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The SAM image encoder (and adapter): ``(embedding [B, 256, S/16, S/16], early feature
        [B, Cv, S/16, S/16])``. Frozen without an adapter."""
        s = self.img_size
        if images.ndim != 4 or images.shape[1] != 3 or tuple(images.shape[2:]) != (s, s):
            raise ValueError(f"images must be [B, 3, {s}, {s}] (preprocessed), got {tuple(images.shape)}")
        self._captured, self._capturing = None, True
        try:
            embedding, interm = self.sam.image_encoder(images)
        finally:
            self._capturing = False
        captured, self._captured = self._captured, None
        if self._hooked:
            if captured is None:
                raise RuntimeError("the image encoder's early-feature hook (block 0) did not run")
            # EfficientSAM's block-0 output, tokens [B, h*h, C]
            return embedding, captured.reshape(interm[0].shape).permute(0, 3, 1, 2)
        return embedding, interm[0].permute(0, 3, 1, 2)

    def complete_backbone_features(self, embedding: torch.Tensor, early: torch.Tensor) -> ImageFeatures:
        """``encode_backbone``'s output -> :class:`ImageFeatures` (runs the trainable G.S. half)."""
        mask_features, grasp_features = self.decoder.image_features(embedding, early)
        # Only the fused early feature is kept; dropping ViT's other 11 block outputs frees ~37 MB
        # per image at 1024.
        return ImageFeatures(embedding, [early.permute(0, 2, 3, 1)], mask_features, grasp_features)

    def encode_image(self, images: torch.Tensor) -> ImageFeatures:
        """Encode preprocessed images ``[B, 3, S, S]`` once; reuse the result for any prompts."""
        return self.complete_backbone_features(*self.encode_backbone(images))

    def decode(
        self,
        features: ImageFeatures,
        point_coords: torch.Tensor | None = None,
        point_labels: torch.Tensor | None = None,
        boxes: torch.Tensor | None = None,
    ) -> GraspOutput:
        """Predict mask and grasp maps for ``P`` prompts per image (see the module docstring)."""
        coords, labels = labelled_prompts(
            features.batch_size, point_coords, point_labels, boxes,
            pad_without_box=self.sam.prompt_encoder.pads_without_box, device=features.embedding.device,
        )
        return self.decode_labelled_points(
            features.embedding, features.mask_features, features.grasp_features, coords, labels
        )

    def decode_labelled_points(
        self,
        embedding: torch.Tensor,
        mask_features: torch.Tensor,
        grasp_features: torch.Tensor,
        coords: torch.Tensor,
        labels: torch.Tensor,
    ) -> GraspOutput:
        """:meth:`decode` after validation, for ``[B, P, T, 2]`` / ``[B, P, T]`` prompts in the
        labelled-point form of ``prompt_encoder.labelled_points`` (box corners labelled 2 / 3, SAM's
        padding point included). The exported ONNX decoder graph is this method (``graspsam.export``)."""
        b, p, t = labels.shape
        encoder = self.sam.prompt_encoder
        sparse = encoder.embed_labelled_points(coords.reshape(b * p, t, 2), labels.reshape(b * p, t))
        no_mask = getattr(encoder, "no_mask_embed", None)
        if fast_paths_enabled():
            # The dense prompt added once per image, then repeated in the encoder's channels-last
            # layout: the transformer's image tokens are then contiguous rows, so its projections
            # take the plain matrix product instead of copying a transposed operand first.
            src = embedding if no_mask is None else embedding + no_mask.weight.reshape(1, -1, 1, 1)
            if p > 1:
                src = src.repeat_interleave(p, dim=0).contiguous(memory_format=torch.channels_last)
        else:
            src = embedding.repeat_interleave(p, dim=0)
            if no_mask is not None:  # SAM's dense prompt without a mask; EfficientSAM has none
                src = src + no_mask.weight.reshape(1, -1, 1, 1)
        out = self.decoder(
            self.sam.mask_decoder, src, encoder.get_dense_pe(), sparse, mask_features, grasp_features
        )
        return GraspOutput(**{k: out[k].view(b, p, *out[k].shape[-2:]) for k in OUTPUT_FIELDS})

    def forward(
        self,
        images: torch.Tensor,
        point_coords: torch.Tensor | None = None,
        point_labels: torch.Tensor | None = None,
        boxes: torch.Tensor | None = None,
    ) -> GraspOutput:
        return self.decode(self.encode_image(images), point_coords, point_labels, boxes)


def build_graspsam_from_config(
    config: GraspSAMConfig,
    sam_checkpoint: str | Path | None = None,
    *,
    seed: int = 0,
    sam: nn.Module | None = None,
) -> GraspSAM:
    """Build from a config. ``sam_checkpoint``: see :func:`build_graspsam`; ``sam``: use this SAM
    instead of building one. Random initialisation is seeded (``seed``) and does not touch the
    global RNG."""
    if sam is None:
        from .backbones import build_sam

        sam = build_sam(config.backbone, checkpoint=sam_checkpoint, seed=seed, **config.sam_overrides)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = GraspSAM(sam, config)
    # Where the frozen weights came from; saved with trainable-only files so loading can rebuild them.
    model.sam_source = None if sam_checkpoint is None else str(sam_checkpoint)
    return model
