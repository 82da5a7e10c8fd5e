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
from graspsam.utils.config import check_keys

from .adapters import ADAPTER_KINDS, EncoderAdapter, block_width, build_adapter, encoder_block_groups
from .grasp_decoder import GraspDecoder, check_angle_bins, check_angle_quality, check_early_strides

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


@dataclass
class GraspSAMConfig:
    """Everything needed to rebuild a GraspSAM model (stored as ``config.json`` beside its weights).

    ``width_scale``: predicted ``width`` = opening in input pixels / ``width_scale``; ``None`` at
    build time means ``img_size / 2`` (512 at 1024, as in the official code). ``img_size`` is filled
    in from the backbone. ``fusion_dim`` is the middle width of the early-feature upsamplers.
    ``early_strides``: which early encoder features the G.S. block adds: 16, the paper's
    ``interm[0]`` at S/16; 4, TinyViT's convolutional stage-0 output at S/4 (MobileSAM family only;
    :mod:`graspsam.modeling.grasp_decoder` says why a small input wants it); ``(16, 4)``: both.
    ``angle_bins`` (0: the paper's regression of cos 2θ, sin 2θ): classify the grasp angle over that many
    bins instead (:mod:`graspsam.modeling.grasp_decoder` says why); with ``angle_quality`` each bin
    carries its own grasp quality and opening (same module). ``mask_shape``: the grasp branch also
    sees the prompt's predicted mask (same module).
    ``sam_overrides`` go to ``build_sam`` (used by the tiny test configurations).
    ``zoom`` (0: off): the model was trained on crops around the prompted object (``data.zoom``), and
    :class:`graspsam.inference.predictor.GraspPredictor` refines each prompt on such a crop, a square
    ``zoom`` times the first-pass mask's longer side, at least ``zoom_min_side`` original pixels.
    """

    backbone: str = "efficient_sam_vitt"
    adapter: str = "rein"
    rein_variant: str = "auto"
    rein_rank: int = 16
    rein_tokens: int = 100
    lora_rank: int = 4
    lora_alpha: float = 4.0
    fusion_dim: int = 128
    early_strides: tuple[int, ...] = (16,)
    angle_bins: int = 0
    angle_quality: bool = False
    mask_shape: bool = False
    width_scale: float | None = None
    img_size: int | None = None
    sam_overrides: dict[str, Any] = field(default_factory=dict)
    name: str | None = None
    zoom: float = 0.0
    zoom_min_side: int = 64

    def __post_init__(self) -> None:
        if self.adapter not in ADAPTER_KINDS:
            raise ValueError(f"adapter must be one of {ADAPTER_KINDS}, got {self.adapter!r}")
        if self.width_scale is not None and not self.width_scale > 0:
            raise ValueError(f"width_scale must be > 0, got {self.width_scale}")
        if self.zoom < 0 or (self.zoom and self.zoom < 1) or self.zoom_min_side < 1:
            raise ValueError(f"zoom must be 0 (off) or >= 1 and zoom_min_side >= 1, got "
                             f"{self.zoom}, {self.zoom_min_side}")
        self.early_strides = check_early_strides(self.early_strides)  # JSON gives a list
        check_angle_bins(self.angle_bins)
        if not isinstance(self.mask_shape, bool):
            raise ValueError(f"mask_shape must be true or false, got {self.mask_shape!r}")
        check_angle_quality(self.angle_quality, self.angle_bins)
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
        if not 1 <= self.zoom_min_side <= 100_000:
            raise ValueError(f"zoom_min_side must be in [1, 100000], got {self.zoom_min_side}")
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
        check_keys(cls, data, "GraspSAMConfig")
        return cls(**data)

    def replace(self, **overrides: Any) -> GraspSAMConfig:
        return GraspSAMConfig.from_dict({**self.to_dict(), **overrides})


@dataclass
class ImageFeatures:
    """What the decoder needs from an image, computed once and shared by all its prompts.

    ``embedding [B, 256, S/16, S/16]``; ``interm``: the encoder's early features fused by the G.S.
    block, one per ``early_strides`` entry, channels-last (``[B, S/16, S/16, Cv]`` for the paper's
    ``interm[0]``, ``[B, S/4, S/4, Cv4]`` for stride 4; the encoder's other intermediate features
    are not kept);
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
    width (opening / ``width_scale``, >= 0). A model with ``angle_bins = A`` also gives the bin logits
    ``angle_logits`` ``[B, P, A, S/4, S/4]`` (the loss trains them), and cos 2θ, sin 2θ are the
    unit vector of the angle they pick. With ``angle_quality`` also ``width_bins`` ``[B, P, A, S/4, S/4]``,
    the opening per angle bin; ``angle_logits`` are then per-angle quality logits (sigmoid)."""

    mask: torch.Tensor
    quality: torch.Tensor
    angle_cos: torch.Tensor
    angle_sin: torch.Tensor
    width: torch.Tensor
    angle_logits: torch.Tensor | None = None
    width_bins: torch.Tensor | None = None

    def as_dict(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in OUTPUT_FIELDS}

    def angle(self) -> torch.Tensor:
        """Grasp angle in radians, in [-pi/2, pi/2] (from the doubled-angle encoding)."""
        return 0.5 * torch.atan2(self.angle_sin, self.angle_cos)


def early_feature_dim(sam: nn.Module, stride: int = 16) -> int:
    """Channels ``Cv`` of the early feature, read from the module structure (no forward pass)."""
    encoder = sam.image_encoder
    if stride == 4:
        return int(_stage0_merge(sam).conv1.c.in_channels)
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


def _stage0_merge(sam: nn.Module) -> nn.Module:
    """TinyViT's merge after its convolutional stage 0, whose input is the S/4 stage-0 output."""
    layers = getattr(sam.image_encoder, "layers", None)
    merge = getattr(layers[0], "downsample", None) if layers is not None and len(layers) else None
    if sam.family != "mobile_sam" or merge is None:
        raise ValueError("early stride 4 needs a MobileSAM (TinyViT) encoder, whose convolutional "
                         f"stage 0 gives an S/4 feature; this backbone is {sam.family!r}")
    return merge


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
        strides = self.config.early_strides
        early_dims = [early_feature_dim(sam, stride) for stride in strides]
        self.decoder = GraspDecoder(
            early_dims, config.fusion_dim, transformer_dim, strides, config.angle_bins, config.mask_shape,
            config.angle_quality,
        )

        self.sam_source: str | None = None  # set by the builders: where SAM's weights came from
        # Early features the encoder does not return are taken by hooks, per stride, only while
        # encode_backbone runs (direct encoder calls keep nothing alive).
        self._captured: dict[int, torch.Tensor] = {}
        self._capturing = False
        self._hooked: set[int] = set()
        if 4 in strides:
            # The stage-0 output is the input of its merge, [B, Cv4, S/4, S/4]; no adapter reaches it.
            _stage0_merge(sam).register_forward_pre_hook(self._capture_stage0)
            self._hooked.add(4)
        if 16 in strides and sam.family == "efficient_sam" and self.adapter is not None:
            # EfficientSAM: the official code records interm[0] before block 0's adapter runs, so the
            # early feature is the frozen block-0 output. A hook placed ahead of the adapter's keeps that.
            sam.image_encoder.blocks[0].register_forward_hook(self._capture_block0, prepend=True)
            self._hooked.add(16)

    def _capture_block0(self, module: nn.Module, inputs: Any, output: torch.Tensor) -> None:
        if self._capturing:
            self._captured[16] = output

    def _capture_stage0(self, module: nn.Module, inputs: tuple[torch.Tensor, ...]) -> None:
        if self._capturing:
            self._captured[4] = inputs[0]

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
    def encode_backbone(self, images: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The SAM image encoder (and adapter): ``(embedding [B, 256, S/16, S/16], early features)``,
        one ``[B, C, h, h]`` map per ``early_strides`` entry. Frozen without an adapter."""
        s = self.img_size
        if images.ndim != 4 or images.shape[1] != 3 or tuple(images.shape[2:]) != (s, s):
            raise ValueError(f"images must be [B, 3, {s}, {s}] (preprocessed), got {tuple(images.shape)}")
        self._captured, self._capturing = {}, True
        try:
            embedding, interm = self.sam.image_encoder(images)
        finally:
            self._capturing = False
        captured, self._captured = self._captured, {}
        missing = sorted(self._hooked - set(captured))
        if missing:
            raise RuntimeError(f"the image encoder's early-feature hooks for strides {missing} did not run")
        early = []
        for stride in self.config.early_strides:
            if stride == 4:  # TinyViT's stage-0 output, a [B, C, S/4, S/4] map already
                early.append(captured[4])
            elif 16 in captured:  # EfficientSAM's block-0 output, tokens [B, h*h, C]
                early.append(captured[16].reshape(interm[0].shape).permute(0, 3, 1, 2))
            else:
                early.append(interm[0].permute(0, 3, 1, 2))
        return embedding, early

    def complete_backbone_features(self, embedding: torch.Tensor, early: list[torch.Tensor]) -> ImageFeatures:
        """``encode_backbone``'s output -> :class:`ImageFeatures` (runs the trainable G.S. half)."""
        mask_features, grasp_features = self.decoder.image_features(embedding, early)
        # Only the fused early features are kept; dropping ViT's other 11 block outputs frees ~37 MB
        # per image at 1024.
        return ImageFeatures(embedding, [e.permute(0, 2, 3, 1) for e in early], mask_features, grasp_features)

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
        src = embedding.repeat_interleave(p, dim=0)
        no_mask = getattr(encoder, "no_mask_embed", None)
        if no_mask is not None:  # SAM's dense prompt without a mask; EfficientSAM has none
            src = src + no_mask.weight.reshape(1, -1, 1, 1)
        out = self.decoder(
            self.sam.mask_decoder, src, encoder.get_dense_pe(), sparse, mask_features, grasp_features
        )
        fields = {k: out[k].view(b, p, *out[k].shape[-2:]) for k in OUTPUT_FIELDS}
        for key in ("angle_logits", "width_bins"):
            if key in out:
                fields[key] = out[key].view(b, p, *out[key].shape[-3:])
        return GraspOutput(**fields)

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
