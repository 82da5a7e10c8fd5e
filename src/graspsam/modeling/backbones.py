"""Registry of Segment Anything backbones: name -> builder, official checkpoint file.

``build_sam(name, checkpoint=None, **overrides)`` builds a :class:`~graspsam.modeling.sam.Sam`:

* ``checkpoint=None``: random initialisation, deterministic (seeded with ``seed``, default 0).
* ``checkpoint="pretrained"``: the registered official file, from the cache or downloaded into it
  (see ``weights.py``; offline, the error says which file to put where).
* ``checkpoint=<path>``: that local file (never the network). Loaded strictly.

``overrides`` are passed to the family builder (e.g. ``img_size``, ``classification_head``).

Where the numbers come from: architecture hyper-parameters are the official builders' values
(MobileSAM ``build_sam_vit_t``: TinyViT-5M, dims 64/128/160/320, depths 2/2/6/2, heads 2/4/5/10,
windows 7/7/14/7; EfficientSAM ``build_efficient_sam``: 16-px patches, depth 12, 192-d/3 heads or
384-d/6 heads, decoder depth 2, MLP 2048, 8 heads, upscaling 64/32, IoU head depth 3 - 1); file
names, URLs, the MobileSAM size and the SHA-256 pins are from ``notes/weights_backbones.md`` §1 (the
authors publish no hashes; the pins are the ones third-party registries agree on).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from graspsam.modeling.efficient_vit import EfficientViT
from graspsam.modeling.mask_decoder import EfficientSamMaskDecoder, SamMaskDecoder
from graspsam.modeling.prompt_encoder import EfficientSamPromptEncoder, SamPromptEncoder
from graspsam.modeling.sam import Sam
from graspsam.modeling.tiny_vit import TinyViT
from graspsam.modeling.transformer import TwoWayTransformer
from graspsam.modeling.weights import (
    OPTIONAL_KEYS,
    CheckpointError,
    download,
    load_state_dict_strict,
    read_state_dict,
)

__all__ = [
    "BACKBONES",
    "BackboneSpec",
    "build_sam",
    "checkpoint_path",
    "get_backbone",
    "list_backbones",
    "register_backbone",
]

PRETRAINED = "pretrained"


@dataclass(frozen=True)
class BackboneSpec:
    """One registered backbone.

    Attributes:
        name: registry name.
        family: ``"mobile_sam"`` or ``"efficient_sam"``.
        builder: family builder; called as ``builder(**defaults, **overrides)``.
        defaults: the keyword arguments that make this configuration.
        description: one line for ``graspsam info``.
        url, filename, size, sha256: the official checkpoint (None where there is none / unknown).
        container: layout of the official file: ``"flat"``, ``"model"`` (``{'model': sd}``) or
            ``"zip"`` (a zip archive holding the ``{'model': sd}`` .pt file).
    """

    name: str
    family: str
    builder: Callable[..., Sam]
    defaults: dict[str, Any] = field(default_factory=dict)
    description: str = ""
    url: str | None = None
    filename: str | None = None
    size: int | None = None
    sha256: str | None = None
    container: str | None = None

    def build(self, **overrides: Any) -> Sam:
        params = inspect.signature(self.builder).parameters
        unknown = sorted(set(overrides) - set(params))
        if unknown:
            raise ValueError(
                f"unknown option(s) {unknown} for backbone {self.name!r}; accepted: {sorted(params)}"
            )
        return self.builder(**{**self.defaults, **overrides})


BACKBONES: dict[str, BackboneSpec] = {}


def register_backbone(spec: BackboneSpec) -> BackboneSpec:
    if spec.name in BACKBONES:
        raise ValueError(f"backbone {spec.name!r} is already registered")
    BACKBONES[spec.name] = spec
    return spec


def list_backbones() -> list[str]:
    return list(BACKBONES)


def get_backbone(name: str) -> BackboneSpec:
    try:
        return BACKBONES[name]
    except KeyError:
        raise ValueError(f"unknown backbone {name!r}; registered: {', '.join(BACKBONES)}") from None


# --------------------------------------------------------------------------- family builders
def build_mobile_sam(
    img_size: int = 1024,
    embed_dims: Sequence[int] = (64, 128, 160, 320),
    depths: Sequence[int] = (2, 2, 6, 2),
    num_heads: Sequence[int] = (2, 4, 5, 10),
    window_sizes: Sequence[int] = (7, 7, 14, 7),
    merge_strides: Sequence[int] = (2, 2, 1),
    classification_head: bool = True,
    prompt_embed_dim: int = 256,
    decoder_depth: int = 2,
    decoder_mlp_dim: int = 2048,
    decoder_num_heads: int = 8,
) -> Sam:
    """MobileSAM: TinyViT image encoder, SAM prompt encoder, SAM mask decoder (ReLU transformer MLP)."""
    encoder = TinyViT(
        img_size=img_size,
        embed_dims=embed_dims,
        depths=depths,
        num_heads=num_heads,
        window_sizes=window_sizes,
        merge_strides=merge_strides,
        out_chans=prompt_embed_dim,
        classification_head=classification_head,
    )
    e = img_size // 16
    prompt = SamPromptEncoder(prompt_embed_dim, (e, e), (img_size, img_size), mask_in_chans=16)
    transformer = TwoWayTransformer(
        decoder_depth, prompt_embed_dim, decoder_num_heads, decoder_mlp_dim, activation=nn.ReLU, style="sam"
    )
    decoder = SamMaskDecoder(
        prompt_embed_dim, transformer, num_multimask_outputs=3, iou_head_depth=3, iou_head_hidden_dim=256
    )
    return Sam(encoder, prompt, decoder, family="mobile_sam", img_size=img_size)


def build_efficient_sam(
    img_size: int = 1024,
    patch_size: int = 16,
    embed_dim: int = 192,
    depth: int = 12,
    num_heads: int = 3,
    pretrain_img_size: int = 224,
    prompt_embed_dim: int = 256,
    decoder_depth: int = 2,
    decoder_mlp_dim: int = 2048,
    decoder_num_heads: int = 8,
) -> Sam:
    """EfficientSAM: plain ViT encoder, its prompt encoder (no dense prompt), its mask decoder (GELU)."""
    if patch_size != 16:
        raise ValueError("SAM decoders need a stride-16 embedding; patch_size must be 16")
    encoder = EfficientViT(
        img_size=img_size,
        patch_size=patch_size,
        embed_dim=embed_dim,
        depth=depth,
        num_heads=num_heads,
        out_chans=prompt_embed_dim,
        pretrain_img_size=pretrain_img_size,
    )
    e = img_size // 16
    prompt = EfficientSamPromptEncoder(prompt_embed_dim, (e, e), (img_size, img_size))
    transformer = TwoWayTransformer(
        decoder_depth,
        prompt_embed_dim,
        decoder_num_heads,
        decoder_mlp_dim,
        activation=nn.GELU,
        style="efficient_sam",
    )
    decoder = EfficientSamMaskDecoder(
        prompt_embed_dim,
        transformer,
        num_multimask_outputs=3,
        iou_head_depth=2,
        iou_head_hidden_dim=256,
        upscaling_layer_dims=(64, 32),
    )
    return Sam(encoder, prompt, decoder, family="efficient_sam", img_size=img_size)


register_backbone(
    BackboneSpec(
        name="mobile_sam",
        family="mobile_sam",
        builder=build_mobile_sam,
        description="MobileSAM: TinyViT-5M encoder + SAM prompt encoder / mask decoder",
        url="https://github.com/ChaoningZhang/MobileSAM/raw/master/weights/mobile_sam.pt",
        filename="mobile_sam.pt",
        size=40_728_226,
        sha256="6dbb90523a35330fedd7f1d3dfc66f995213d81b29a5ca8108dbcdd4e37d6c2f",
        container="flat",
    )
)
register_backbone(
    BackboneSpec(
        name="efficient_sam_vitt",
        family="efficient_sam",
        builder=build_efficient_sam,
        defaults={"embed_dim": 192, "num_heads": 3},
        description="EfficientSAM-Ti: ViT-t (192-d, 3 heads) encoder + EfficientSAM decoder",
        url="https://github.com/yformer/EfficientSAM/raw/main/weights/efficient_sam_vitt.pt",
        filename="efficient_sam_vitt.pt",
        sha256="dff858b19600a46461cbb7de98f796b23a7a888d9f5e34c0b033f7d6eb9e4e6a",
        container="model",
    )
)
register_backbone(
    BackboneSpec(
        name="efficient_sam_vits",
        family="efficient_sam",
        builder=build_efficient_sam,
        defaults={"embed_dim": 384, "num_heads": 6},
        description="EfficientSAM-S: ViT-s (384-d, 6 heads) encoder + EfficientSAM decoder",
        url="https://github.com/yformer/EfficientSAM/raw/main/weights/efficient_sam_vits.pt.zip",
        filename="efficient_sam_vits.pt.zip",
        container="zip",
    )
)
# The bundled default model's backbone (docs/default_model.md): a small TinyViT at 256 px that trains
# on a CPU; its weights come from our own segmentation pretraining on simulated scenes, not SA-1B.
register_backbone(
    BackboneSpec(
        name="mobile_sam_sim",
        family="mobile_sam",
        builder=build_mobile_sam,
        defaults={
            "img_size": 256,
            "embed_dims": (32, 64, 96, 128),
            "depths": (1, 1, 2, 1),
            "num_heads": (1, 2, 3, 4),
            "window_sizes": (7, 7, 14, 7),
            "decoder_mlp_dim": 512,
            "classification_head": False,
        },
        description="TinyViT 32/64/96/128 at 256 px, the bundled graspsam_default's SAM (no official file)",
    )
)
# Tiny configurations: the same code with small widths, for fast tests. No checkpoints.
register_backbone(
    BackboneSpec(
        name="mobile_sam_tiny",
        family="mobile_sam",
        builder=build_mobile_sam,
        defaults={
            "img_size": 128,
            "embed_dims": (16, 32, 48, 64),
            "depths": (1, 1, 1, 1),
            "num_heads": (1, 2, 2, 2),
            "window_sizes": (7, 7, 7, 8),
            "decoder_mlp_dim": 256,
        },
        description="test config: TinyViT 16/32/48/64 at 128 px (windows 7/7/8 exercise padding)",
    )
)
register_backbone(
    BackboneSpec(
        name="efficient_sam_tiny",
        family="efficient_sam",
        builder=build_efficient_sam,
        defaults={
            "img_size": 128,
            "embed_dim": 32,
            "depth": 2,
            "num_heads": 2,
            "pretrain_img_size": 64,
            "decoder_mlp_dim": 256,
        },
        description="test config: ViT 32-d, 2 blocks at 128 px (4x4 position grid resized to 8x8)",
    )
)


# --------------------------------------------------------------------------- public entry points
def checkpoint_path(name: str, *, download_missing: bool = True, progress: bool = True) -> Path:
    """Path of backbone ``name``'s official checkpoint in the cache, downloading it if needed."""
    spec = get_backbone(name)
    if spec.url is None or spec.filename is None:
        raise CheckpointError(f"backbone {name!r} has no official checkpoint")
    if not download_missing:
        from graspsam.modeling.weights import cache_dir

        path = cache_dir() / spec.filename
        if not path.is_file():
            raise CheckpointError(f"{spec.filename} is not in the cache; put it at {path} (from {spec.url})")
        return path
    return download(
        spec.url,
        spec.filename,
        size=spec.size,
        sha256=spec.sha256,
        what=f"{name} checkpoint",
        progress=progress,
    )


def build_sam(
    name: str,
    checkpoint: str | Path | None = None,
    *,
    seed: int = 0,
    **overrides: Any,
) -> Sam:
    """Build backbone ``name``; see the module docstring for ``checkpoint``."""
    spec = get_backbone(name)
    # Seeded, isolated RNG: the same name and seed give the same random weights, and building a model
    # does not disturb the caller's global RNG stream.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        sam = spec.build(**overrides)
    sam.backbone_name = name
    if checkpoint is None:
        return sam
    if isinstance(checkpoint, str) and checkpoint == PRETRAINED and not Path(checkpoint).exists():
        path = checkpoint_path(name)
    else:
        path = Path(checkpoint).expanduser()
    state = read_state_dict(path)
    load_state_dict_strict(sam, state, optional_prefixes=OPTIONAL_KEYS.get(spec.family, ()), source=str(path))
    return sam


def resolve_sam_checkpoint(backbone: str, checkpoint: str | None) -> str | None:
    """``"pretrained"`` -> itself when the backbone has official weights, else None (test backbones)."""
    if checkpoint != "pretrained":
        return checkpoint
    return checkpoint if getattr(get_backbone(backbone), "url", None) else None
