"""The Lightning module: one training step of GraspSAM (or a baseline) with the paper's recipe.

Batches follow the contract in :mod:`graspsam.training.datamodule`. Only parameters with
``requires_grad`` reach AdamW, and only they (plus buffers) are written to checkpoints: the frozen SAM
weights come back from the SAM checkpoint, so a checkpoint is megabytes, not the whole backbone.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch import nn

from graspsam.evaluation.metric import grasp_success
from graspsam.modeling.backbones import resolve_sam_checkpoint
from graspsam.modeling.baselines import BASELINE_INPUT_SIZE, BaselineGraspModel, modality_channels
from graspsam.modeling.registry import build_graspsam, bundled_model_path, get_graspsam_config
from graspsam.modeling.serialization import CheckpointError
from graspsam.training.config import ModelConfig, TrainConfig
from graspsam.training.losses import GraspLoss


def build_model(config: ModelConfig) -> nn.Module:
    """The network a :class:`ModelConfig` names: GraspSAM from the model registry, or a baseline."""
    if config.arch == "graspsam":
        extra = {} if config.fusion_dim is None else {"fusion_dim": int(config.fusion_dim)}
        if config.init_weights:
            model = build_graspsam_at(config.graspsam_name, config.img_size, None, **extra)
            return init_from_saved(model, config.init_weights)
        return build_graspsam_at(config.graspsam_name, config.img_size, config.sam_checkpoint, **extra)
    size = config.baseline_input_size or BASELINE_INPUT_SIZE[config.arch]
    model = BaselineGraspModel(
        config.arch,
        modality_channels(config.baseline_modality),
        size,
        config.baseline_channels,
        config.baseline_dropout,
    )
    return init_baseline_from_saved(model, config.init_weights) if config.init_weights else model


def init_baseline_from_saved(model: nn.Module, source: str) -> nn.Module:
    """Copy the weights of a saved baseline (an export folder or a training run's folder) into
    ``model``: continuing a baseline's training, as ``init_weights`` continues GraspSAM's. A saved
    network of another architecture, modality or size is refused with what differs."""
    from graspsam.modeling.baselines.net import load_baseline_net

    if not Path(source).exists():
        raise CheckpointError(f"model.init_weights: {source} is not a path to a saved baseline")
    saved, _ = load_baseline_net(source)
    own_state, saved_state = model.state_dict(), saved.state_dict()
    differ = [k for k in ("arch", "in_channels", "input_size") if getattr(saved, k) != getattr(model, k)]
    shapes = sorted(k for k in set(own_state) | set(saved_state)
                    if k not in own_state or k not in saved_state
                    or own_state[k].shape != saved_state[k].shape)
    if differ or shapes:
        raise CheckpointError(
            f"model.init_weights: {source} is not this baseline: "
            f"{ {k: (getattr(saved, k), getattr(model, k)) for k in differ} } (saved, configured), "
            f"keys or shapes {shapes[:5]}")
    model.load_state_dict(saved_state)
    return model


def init_from_saved(model: nn.Module, source: str) -> nn.Module:
    """Copy every weight of the saved GraspSAM ``source`` (a bundled name, a model folder or file) into
    ``model``; a saved model of another architecture is refused with the keys that differ."""
    from graspsam.modeling.serialization import load_graspsam

    path = bundled_model_path(source) or Path(source)
    if not path.exists():
        raise CheckpointError(f"model.init_weights: {source} is neither a bundled model nor a path")
    saved = load_graspsam(path).state_dict()
    own = model.state_dict()
    missing, unexpected = sorted(set(own) - set(saved)), sorted(set(saved) - set(own))
    shapes = sorted(k for k in set(own) & set(saved) if own[k].shape != saved[k].shape)
    if missing or unexpected or shapes:
        raise CheckpointError(f"model.init_weights: {source} is not this architecture: missing "
                              f"{missing[:5]}, unexpected {unexpected[:5]}, other shapes {shapes[:5]}")
    model.load_state_dict(saved)
    return model


def build_graspsam_at(name: str, img_size: int | None = None, sam_checkpoint: str | None = None,
                      **overrides: Any) -> nn.Module:
    """``build_graspsam`` at another input size than the backbone's native one (the SAM input size is a
    backbone override; positional embeddings are resized by the backbone builder)."""

    base = get_graspsam_config(name)
    sam_checkpoint = resolve_sam_checkpoint(base.backbone, sam_checkpoint)
    if img_size is None:
        return build_graspsam(name, sam_checkpoint=sam_checkpoint, **overrides)
    sam_overrides = {**base.sam_overrides, "img_size": int(img_size)}
    return build_graspsam(name, sam_checkpoint=sam_checkpoint, sam_overrides=sam_overrides, **overrides)


class FeatureCache:
    """Frozen-encoder outputs per sample, so that without an adapter only the first epoch pays for the
    image encoder. In memory by default; with ``directory``, one safetensors file per sample.

    Keyed by sample index and, with ``data.augment=dihedral``, by the symmetry applied: a key always
    names the same input image.
    """

    def __init__(self, directory: str | None = None) -> None:
        self.directory = directory
        self._memory: dict[str, Any] = {}
        self.hits = 0
        self.misses = 0

    def _path(self, key: str) -> Any:
        from pathlib import Path

        return Path(self.directory) / f"{key}.safetensors"

    def get(self, key: str) -> Any | None:
        if self.directory is None:
            return self._memory.get(key)
        path = self._path(key)
        if not path.exists():
            return None
        from safetensors.torch import load_file

        return load_file(str(path))

    def put(self, key: str, value: Any) -> None:
        if self.directory is None:
            self._memory[key] = value
            return
        from pathlib import Path

        from safetensors.torch import save_file

        Path(self.directory).mkdir(parents=True, exist_ok=True)
        save_file(value, str(self._path(key)))


def _flatten_features(features: Any) -> tuple[dict[str, torch.Tensor], Any]:
    """Features (a dataclass / tuple / list / dict of tensors) -> flat tensor dict + a rebuild spec."""
    flat: dict[str, torch.Tensor] = {}

    def walk(obj: Any, prefix: str) -> Any:
        if isinstance(obj, torch.Tensor):
            flat[prefix] = obj
            return ("t", prefix)
        if obj is None:
            return ("n",)
        if dataclasses.is_dataclass(obj):
            return (
                "d",
                type(obj),
                {f.name: walk(getattr(obj, f.name), f"{prefix}.{f.name}") for f in dataclasses.fields(obj)},
            )
        if isinstance(obj, (list, tuple)):
            return ("l", type(obj), [walk(v, f"{prefix}.{i}") for i, v in enumerate(obj)])
        if isinstance(obj, dict):
            return ("m", {k: walk(v, f"{prefix}.{k}") for k, v in obj.items()})
        return ("v", obj)

    return flat, walk(features, "f")


def _rebuild_features(flat: dict[str, torch.Tensor], spec: Any) -> Any:
    kind = spec[0]
    if kind == "t":
        return flat[spec[1]]
    if kind == "n":
        return None
    if kind == "d":
        return spec[1](**{k: _rebuild_features(flat, v) for k, v in spec[2].items()})
    if kind == "l":
        return spec[1](_rebuild_features(flat, v) for v in spec[2])
    if kind == "m":
        return {k: _rebuild_features(flat, v) for k, v in spec[1].items()}
    return spec[1]


class GraspModule(L.LightningModule):
    """Trains any model with ``forward(images, point_coords, point_labels, boxes) -> GraspOutput``;
    with ``encode_image`` / ``decode`` and a frozen encoder it caches the encoder's outputs."""

    def __init__(self, config: TrainConfig, model: nn.Module | None = None) -> None:
        super().__init__()
        self.config = config
        if model is None:
            model = build_model(config.model)
        self.model = model
        self.criterion = GraspLoss(config.loss)
        # Checkpoints hold trainable weights only; on_load_checkpoint checks the keys itself.
        self.strict_loading = False
        self.cache: FeatureCache | None = None
        if config.trainer.cache_features and self._encoder_frozen():
            self.cache = FeatureCache(config.trainer.cache_dir)
        self._feature_spec: Any = None

    # --- model plumbing ---------------------------------------------------------------------------
    def _frozen_split(self) -> tuple[Any, Any] | None:
        """``(encode_frozen, complete)`` when part of ``encode_image`` is frozen and cacheable.

        A model may offer ``encode_frozen(images)`` / ``complete_features(frozen)`` itself. For
        GraspSAM without an adapter the frozen part is the SAM image encoder; the decoder's
        prompt-independent G.S. features are trainable and are recomputed from the cached ones.
        """
        m = self.model
        if callable(getattr(m, "encode_frozen", None)) and callable(getattr(m, "complete_features", None)):
            return m.encode_frozen, m.complete_features
        sam = getattr(m, "sam", None)
        if sam is None or not hasattr(m, "encode_backbone") or getattr(m, "adapter", None) is not None:
            return None
        if any(p.requires_grad for p in sam.image_encoder.parameters()):
            return None

        def encode_frozen(images: torch.Tensor) -> dict[str, torch.Tensor]:
            embedding, early = m.encode_backbone(images)
            return {"embedding": embedding, "early": early}

        def complete(frozen: dict[str, torch.Tensor]) -> Any:
            return m.complete_backbone_features(frozen["embedding"], frozen["early"])

        return encode_frozen, complete

    def _encoder_frozen(self) -> bool:
        return self._frozen_split() is not None

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.model.parameters() if p.requires_grad]

    def train(self, mode: bool = True) -> GraspModule:
        super().train(mode)
        if mode:
            # Frozen BatchNorm (TinyViT) must keep its pretrained statistics: eval mode for it.
            for m in self.model.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm) and not any(
                    p.requires_grad for p in m.parameters()
                ):
                    m.eval()
        return self

    def _encode(self, images: torch.Tensor, keys: list[str] | None) -> Any:
        split = self._frozen_split() if self.cache is not None and keys is not None else None
        if split is None:
            return self.model.encode_image(images)
        encode_frozen, complete = split
        cached = [self.cache.get(k) for k in keys]
        if all(c is not None for c in cached) and self._feature_spec is not None:
            self.cache.hits += len(keys)
            flat = {n: torch.cat([c[n] for c in cached]).to(images.device) for n in cached[0]}
            return complete(_rebuild_features(flat, self._feature_spec))
        self.cache.misses += len(keys)
        with torch.no_grad():
            frozen = encode_frozen(images)
        flat, spec = _flatten_features(frozen)
        self._feature_spec = spec
        for i, k in enumerate(keys):
            self.cache.put(k, {n: t[i : i + 1].detach().cpu().contiguous() for n, t in flat.items()})
        return complete(frozen)

    def forward(self, batch: dict[str, Any]) -> Any:
        images = batch["image"]
        coords, labels, boxes = batch.get("point_coords"), batch.get("point_labels"), batch.get("box")
        if not (hasattr(self.model, "encode_image") and hasattr(self.model, "decode")):
            return self.model(images, coords, labels, boxes)
        keys = None
        if self.cache is not None and "index" in batch:
            stage = "train" if self.training else "val"
            keys = [f"{stage}_{int(i)}" for i in batch["index"]]
            if "dihedral" in batch:
                keys = [f"{k}_d{int(d)}" for k, d in zip(keys, batch["dihedral"])]
        features = self._encode(images, keys)
        return self.model.decode(features, coords, labels, boxes)

    # --- Lightning hooks ---------------------------------------------------------------------------
    def _step(self, batch: dict[str, Any], stage: str) -> torch.Tensor:
        out = self(batch)
        loss = self.criterion(out, batch)
        bs = int(batch["image"].shape[0])
        sync = stage == "val"
        for name, value in loss.terms.items():
            self.log(
                f"{stage}/{name}" if name != "total" else f"{stage}/loss",
                value,
                batch_size=bs,
                prog_bar=name == "total",
                on_step=stage == "train",
                on_epoch=True,
                sync_dist=sync,
            )
        if not torch.isfinite(loss.total):
            raise FloatingPointError(f"{stage} loss is {loss.total.item()} at step {self.global_step}")
        return loss.total

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        return self._step(batch, "train")

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        out = self(batch)
        loss = self.criterion(out, batch)
        bs = int(batch["image"].shape[0])
        for name, value in loss.terms.items():
            key = "val/loss" if name == "total" else f"val/{name}"
            self.log(key, value, batch_size=bs, prog_bar=name == "total", on_epoch=True, sync_dist=True)
        if "grasps" in batch:
            # Top-1 success (IoU > 0.25, 30 degrees) on the validation split: trainer.monitor=val/success
            # selects the best checkpoint the way the paper's tables score models.
            rate = self.validation_success(out, batch)
            self.log("val/success", rate, batch_size=bs, prog_bar=True, on_epoch=True, sync_dist=True)
        return loss.total

    def validation_success(self, out: Any, batch: dict[str, Any]) -> float:
        from graspsam.structures.grasp_maps import decode_grasp_maps

        size = int(batch["image"].shape[-1])
        stride = size / int(out.quality.shape[-1])
        width_scale = float(getattr(self.model, "width_scale", size / 2))
        unit = size / 1024.0 / stride  # the recipe's distances are in the 1024-px frame
        preds = decode_grasp_maps(
            out.quality[:, 0],
            out.angle_cos[:, 0],
            out.angle_sin[:, 0],
            out.width[:, 0],
            width_scale=width_scale,
            stride=stride,
            top_k=1,
            sigma_quality=2.0 * unit,
            sigma_angle=2.0 * unit,
            sigma_width=1.0 * unit,
            min_distance=max(1, round(20 * unit)),
        )
        hits = [bool(len(p) and len(g) and grasp_success(p, g).any()) for p, g in zip(preds, batch["grasps"])]
        return float(np.mean(hits)) if hits else 0.0

    def configure_optimizers(self) -> Any:
        o = self.config.optim
        params = self.trainable_parameters()
        if not params:
            raise ValueError("the model has no trainable parameters")
        optimizer = torch.optim.AdamW(params, lr=o.lr, betas=tuple(o.betas), weight_decay=o.weight_decay)
        if o.scheduler == "constant":
            return optimizer
        total = self._total_steps()
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=total, eta_min=o.min_lr)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def _total_steps(self) -> int:
        if self._trainer is None:
            return 1
        trainer = self.trainer
        dm = trainer.datamodule
        if hasattr(dm, "steps_per_epoch"):
            # Not trainer.estimated_stepping_batches: it sets up the train loader before a resumed
            # checkpoint is restored, and Lightning then never restores the loader's position.
            total = dm.steps_per_epoch(trainer.world_size) * trainer.max_epochs
            if trainer.max_steps > 0:
                total = min(total, trainer.max_steps)
        else:
            total = trainer.estimated_stepping_batches
        return max(1, int(total)) if math.isfinite(total) else 1

    def _frozen_keys(self) -> set[str]:
        return {f"model.{n}" for n, p in self.model.named_parameters() if not p.requires_grad}

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        frozen = self._frozen_keys()
        checkpoint["state_dict"] = {k: v for k, v in checkpoint["state_dict"].items() if k not in frozen}
        checkpoint["graspsam_config"] = self.config.to_dict()
        # Dropout draws: restoring the generator makes a resumed run bit-identical to an unbroken one.
        checkpoint["torch_rng_state"] = torch.get_rng_state()

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        expected = set(self.state_dict()) - self._frozen_keys()
        got = set(checkpoint.get("state_dict", {}))
        missing, unexpected = sorted(expected - got), sorted(got - expected)
        if missing or unexpected:
            raise CheckpointError(
                f"checkpoint does not match the model: missing {missing[:5]}"
                f"{'...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}"
            )
        if "torch_rng_state" in checkpoint:
            torch.set_rng_state(checkpoint["torch_rng_state"].to(torch.uint8).cpu())
