"""Stage 1 of the bundled model's recipe: promptable segmentation pretraining of a SAM backbone.

The paper adapts a SAM that was pretrained on SA-1B. No such weights can be obtained offline, so the
bundled model repeats that step on the simulated data first: the whole SAM (image encoder, prompt
encoder, mask decoder) learns to segment the prompted object from points and boxes; stage 2 then
freezes it and trains GraspSAM's adapter and grasp decoder on top, exactly as with official weights.

Prompts are drawn inside the training step (seeded): each batch picks 1, 3, 5 or 10 foreground points
or the box, so one model serves every prompt type. The loss is BCE + Dice on the mask logits, upsampled
to the input resolution as SAM's own recipe does (thin objects vanish on the S/4 grid), plus an MSE on
SAM's IoU head against the measured IoU. Training images get a seeded random dihedral transform
(rotation by a multiple of 90 degrees, optional mirror): exact for masks, and a top-down table scene
stays a plausible scene under it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from graspsam.modeling.sam import Sam
from graspsam.structures.prompts import clicks_of, prompt_kind
from graspsam.training.config import PRECISIONS, bf16_cpu_warning
from graspsam.utils.config import check_keys

# The order is part of the seeded draw in training (an index into this tuple): keep it.
PROMPT_MODES = ("1point", "3points", "5points", "10points", "box")


def sample_prompts(
    masks: torch.Tensor, generator: torch.Generator, mode: str
) -> tuple[tuple[torch.Tensor, torch.Tensor] | None, torch.Tensor | None]:
    """Points ``([B, k, 2], [B, k])`` or boxes ``[B, 4]`` (input pixels, XY) from ``[B, S, S]`` masks."""
    mode = prompt_kind(mode)
    if mode not in PROMPT_MODES:
        raise ValueError(f"unknown prompt mode {mode!r}; choose from {PROMPT_MODES}")
    b, size = masks.shape[0], masks.shape[-1]

    def pixels(i: int) -> tuple[torch.Tensor, torch.Tensor]:
        ys, xs = torch.nonzero(masks[i] > 0.5, as_tuple=True)
        if len(ys) == 0:
            # A fully occluded object (clutter): prompt the image centre; its target is empty, which
            # the loss handles, so one such sample does not abort a whole run.
            c = torch.tensor([size // 2])
            return c, c
        return ys, xs

    if mode == "box":
        boxes = torch.zeros(b, 4)
        for i in range(b):
            ys, xs = pixels(i)
            boxes[i] = torch.stack([xs.min(), ys.min(), xs.max(), ys.max()]).float()
        return None, boxes
    k = clicks_of(mode)
    coords = torch.zeros(b, k, 2)
    for i in range(b):
        ys, xs = pixels(i)
        # With replacement: tiny masks still give k points, so batches keep one shape.
        pick = torch.randint(len(ys), (k,), generator=generator)
        coords[i] = torch.stack([xs[pick], ys[pick]], dim=1).float()
    return (coords, torch.ones(b, k, dtype=torch.long)), None


def segmentation_loss(
    logits: torch.Tensor, iou_pred: torch.Tensor, target: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """BCE + Dice on ``[B, 1, h, w]`` logits, MSE of the IoU head against the achieved IoU.

    A ``target`` of another resolution than ``logits`` (the full-resolution mask) is compared with the
    bilinearly upsampled logits.
    """
    target = target.unsqueeze(1) if target.ndim == 3 else target
    if target.shape[-2:] != logits.shape[-2:]:
        logits = F.interpolate(logits, size=target.shape[-2:], mode="bilinear", align_corners=False)
    bce = F.binary_cross_entropy_with_logits(logits, target)
    prob = logits.sigmoid().flatten(1)
    t = target.flatten(1)
    # The +1 smoothing keeps Dice finite on an empty target (it then rewards an empty prediction).
    dice = 1 - ((2 * (prob * t).sum(1) + 1) / (prob.sum(1) + t.sum(1) + 1)).mean()
    with torch.no_grad():
        hard = (logits.flatten(1) > 0).float()
        inter = (hard * t).sum(1)
        union = ((hard + t) > 0).float().sum(1)
        iou = torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(union))
    iou_loss = F.mse_loss(iou_pred.reshape(-1), iou)
    loss = bce + dice + iou_loss
    return loss, {
        "bce": bce.detach(),
        "dice": dice.detach(),
        "iou_loss": iou_loss.detach(),
        "iou": iou.mean(),
    }


class SamSegmentationModule(L.LightningModule):
    """Trains every parameter of a :class:`Sam` for promptable segmentation."""

    def __init__(
        self, sam: Sam, lr: float = 3e-4, weight_decay: float = 0.01, total_steps: int = 1000,
        warmup_steps: int = 0, seed: int = 0,
    ) -> None:
        super().__init__()
        if total_steps < 1 or not 0 <= warmup_steps < total_steps:
            raise ValueError(f"need total_steps >= 1 and 0 <= warmup_steps < total_steps, got "
                             f"{total_steps}, {warmup_steps}")
        self.sam = sam
        self.lr, self.weight_decay, self.seed = lr, weight_decay, seed
        self.total_steps, self.warmup_steps = int(total_steps), int(warmup_steps)
        self._generator = torch.Generator().manual_seed(seed)

    def _step(self, batch: dict[str, Any], generator: torch.Generator) -> tuple[torch.Tensor, dict]:
        masks = batch["mask"]
        mode = PROMPT_MODES[int(torch.randint(len(PROMPT_MODES), (1,), generator=generator))]
        points, boxes = sample_prompts(masks.cpu(), generator, mode)
        if points is not None:
            points = (points[0].to(self.device), points[1].to(self.device))
        if boxes is not None:
            boxes = boxes.to(self.device)
        logits, iou = self.sam(batch["image"], points=points, boxes=boxes, multimask_output=False)
        return segmentation_loss(logits, iou, masks.to(logits.device, logits.dtype))

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        loss, parts = self._step(batch, self._generator)
        self.log("train/loss", loss, prog_bar=True, batch_size=len(batch["image"]))
        self.log_dict({f"train/{k}": v for k, v in parts.items()}, batch_size=len(batch["image"]))
        return loss

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        # A fixed generator per batch index: the validation figure is comparable across epochs.
        generator = torch.Generator().manual_seed(self.seed * 100003 + batch_idx)
        loss, parts = self._step(batch, generator)
        self.log("val/loss", loss, prog_bar=True, batch_size=len(batch["image"]))
        self.log("val/iou", parts["iou"], prog_bar=True, batch_size=len(batch["image"]))

    def configure_optimizers(self) -> Any:
        import math

        opt = torch.optim.AdamW(self.sam.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        warmup, total = self.warmup_steps, self.total_steps

        def factor(step: int) -> float:
            # Linear warm-up (a ViT trained from scratch diverges at full lr on step 1), then cosine
            # down to 1/100 of the peak at the last step.
            if step < warmup:
                return (step + 1) / warmup
            t = min(1.0, (step - warmup) / max(1, total - warmup))
            return 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * t))

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def save_sam(sam: Sam, path: str | Path) -> Path:
    """Write the SAM state dict as safetensors, in the official key layout (loadable by ``build_sam``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in sam.state_dict().items()}
    save_file(state, str(path), metadata={"backbone": getattr(sam, "backbone_name", "unknown")})
    return path


# --------------------------------------------------------------------------- data and the stage-1 run
class SegmentationSamples(torch.utils.data.Dataset):
    """``(image, object)`` samples of a grasp dataset as SAM segmentation targets.

    Items: ``image [3, S, S]`` (SAM-normalised, MobileSAM's longest-side resize + pad), ``mask [S, S]``
    and ``mask_lowres [S/4, S/4]`` (the decoder's output grid; a low-res cell is foreground when at least
    half of its pixels are).

    ``augment``: each access applies one of the 8 dihedral transforms, drawn from
    ``rng([seed, index, n])`` where ``n`` counts the accesses of that index, so a run is reproducible
    and every epoch sees another orientation. ``cache`` keeps the resized uint8 image and mask in
    memory after the first access (the source files are decoded once per run, not once per epoch).
    """

    def __init__(self, dataset: Any, img_size: int, augment: bool = False, seed: int = 0,
                 cache: bool = False) -> None:
        if img_size % 4:
            raise ValueError(f"img_size must be a multiple of 4, got {img_size}")
        self.dataset = dataset
        self.img_size = int(img_size)
        self.augment, self.seed, self.cache = bool(augment), int(seed), bool(cache)
        self._cached: dict[int, tuple[Any, Any]] = {}
        self._draws: dict[int, int] = {}

    def __len__(self) -> int:
        return len(self.dataset)

    def _load(self, index: int) -> tuple[Any, Any]:
        import numpy as np

        from graspsam.data.transforms import resize_sample

        if index in self._cached:
            return self._cached[index]
        s, _ = resize_sample(self.dataset[index], self.img_size, "longest")
        pair = (np.ascontiguousarray(s["image"]), np.asarray(s["mask"]) > 0.5)
        if self.cache:
            self._cached[index] = pair
        return pair

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        import numpy as np

        from graspsam.data.transforms import normalize_image

        image, mask = self._load(index)
        if self.augment:
            n = self._draws.get(index, 0)
            self._draws[index] = n + 1
            k, flip = np.random.default_rng([self.seed, index, n]).integers(0, [4, 2])
            image, mask = np.rot90(image, k, axes=(0, 1)), np.rot90(mask, k, axes=(0, 1))
            if flip:
                image, mask = image[:, ::-1], mask[:, ::-1]
            image, mask = np.ascontiguousarray(image), np.ascontiguousarray(mask)
        mask = mask.astype(np.float32)
        low = self.img_size // 4
        mask_low = (mask.reshape(low, 4, low, 4).mean(axis=(1, 3)) >= 0.5).astype(np.float32)
        return {
            "image": normalize_image(image),
            "mask": torch.from_numpy(mask),
            "mask_lowres": torch.from_numpy(mask_low),
        }


@dataclass
class PretrainConfig:
    """Stage-1 recipe (``configs/default_model/pretrain.yaml``)."""

    datasets: list[str] = field(default_factory=list)  # FORMAT:ROOT specs, e.g. jacquard:data_sim/x
    backbone: str = "mobile_sam_sim"
    train_split: str = "train"
    val_split: str = "val"
    batch_size: int = 8
    epochs: int = 10
    max_steps: int | None = None  # when set, training stops after this many steps (the schedule's length)
    warmup_steps: int = 0
    augment: bool = True  # seeded dihedral transforms of the training images
    lr: float = 3e-4
    weight_decay: float = 0.01
    seed: int = 0
    max_minutes: float | None = None  # wall-clock cap: the run stops cleanly and saves what it has
    max_val_samples: int | None = 64
    output_dir: str = "runs/default_model/pretrain"
    num_threads: int | None = None
    # A SAM checkpoint to start from instead of a fresh network (its weights only: the optimizer and
    # the warm-up/cosine schedule start anew), so a trained SAM can go on learning on more scenes.
    init_checkpoint: str | None = None
    precision: str = "32-true"  # as trainer.precision; "bf16-mixed" uses the CPU's bfloat16 units

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PretrainConfig:
        check_keys(cls, data, "pretrain config")
        config = cls(**data)
        if not config.datasets:
            raise ValueError("pretrain config: 'datasets' is empty; give FORMAT:ROOT specs")
        if config.batch_size < 1 or config.epochs < 1:
            raise ValueError("pretrain config: batch_size and epochs must be >= 1")
        if config.max_steps is not None and config.max_steps < 1:
            raise ValueError(f"pretrain config: max_steps must be >= 1 or null, got {config.max_steps}")
        if str(config.precision) not in PRECISIONS:
            raise ValueError(f"pretrain config: precision must be one of {PRECISIONS}, "
                             f"got {config.precision!r}")
        if config.init_checkpoint is not None and not Path(config.init_checkpoint).is_file():
            raise ValueError(f"pretrain config: init_checkpoint {config.init_checkpoint} does not exist")
        return config

    @classmethod
    def from_yaml(cls, path: str | Path, overrides: dict[str, Any] | None = None) -> PretrainConfig:
        from graspsam.training.config import read_yaml_mapping

        return cls.from_dict({**read_yaml_mapping(path, "pretrain config"), **(overrides or {})})


def _loader(dataset: Any, batch_size: int, shuffle: bool, seed: int) -> torch.utils.data.DataLoader:
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        generator=torch.Generator().manual_seed(seed) if shuffle else None,
        num_workers=0,
    )


@torch.no_grad()
def evaluate_segmentation(
    sam: Sam, dataset: Any, modes: tuple[str, ...] = ("1point", "10points", "box"), seed: int = 0,
    batch_size: int = 8,
) -> dict[str, float]:
    """Mean IoU of the upsampled mask at input resolution per prompt mode on ``dataset``."""
    sam.eval()
    out = {}
    for m, mode in enumerate(modes):
        generator = torch.Generator().manual_seed(seed * 1009 + m)
        ious = []
        for batch in _loader(dataset, batch_size, False, seed):
            points, boxes = sample_prompts(batch["mask"], generator, mode)
            logits, iou_pred = sam(batch["image"], points=points, boxes=boxes, multimask_output=False)
            _, parts = segmentation_loss(logits, iou_pred, batch["mask"])
            ious.append(parts["iou"] * len(batch["image"]))
        out[mode] = float(torch.stack(ious).sum() / len(dataset)) if ious else float("nan")
    return out


@torch.no_grad()
def recalibrate_batchnorm(sam: Sam, dataset: Any, batch_size: int = 8, max_batches: int | None = None) -> int:
    """Recompute the BatchNorm running statistics of ``sam`` as plain averages over ``dataset``.

    After a short training run the running averages (momentum 0.1) still mix in the statistics of the
    random initial network; GraspSAM then freezes the SAM in eval mode and would inherit them. One
    pass over the training images with cumulative averaging fixes that. Returns the batches seen.
    """
    norms = [m for m in sam.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if not norms:
        return 0
    saved = [(m, m.momentum) for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average over the whole pass
    sam.image_encoder.train()
    seen = 0
    try:
        for batch in _loader(dataset, batch_size, False, 0):
            sam.image_encoder(batch["image"])
            seen += 1
            if max_batches is not None and seen >= max_batches:
                break
    finally:
        for m, momentum in saved:
            m.momentum = momentum
        sam.eval()
    return seen


def pretrain_datasets(config: PretrainConfig, img_size: int) -> tuple[Any, Any]:
    """The training and (capped) validation :class:`SegmentationSamples` of ``config``."""
    from graspsam.training.datamodule import build_datasets

    train_set = SegmentationSamples(build_datasets(config.datasets, config.train_split), img_size,
                                    augment=config.augment, seed=config.seed, cache=True)
    val_set: Any = SegmentationSamples(build_datasets(config.datasets, config.val_split), img_size,
                                       cache=True)
    if config.max_val_samples is not None and len(val_set) > config.max_val_samples:
        # An evenly spaced subset: every dataset of a concatenation keeps its share.
        step = len(val_set) / config.max_val_samples
        val_set = torch.utils.data.Subset(val_set, [int(i * step) for i in range(config.max_val_samples)])
    return train_set, val_set


def pretrain(config: PretrainConfig) -> dict[str, Any]:
    """Run stage 1: train a fresh ``config.backbone`` SAM (or the one at ``config.init_checkpoint``) on
    the datasets' promptable masks.

    Writes ``<output_dir>/sam.safetensors`` (loadable by ``build_sam(backbone, checkpoint=...)``),
    ``metrics.json`` and CSV logs; returns the metrics.
    """
    import time

    from graspsam.modeling.backbones import build_sam

    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    L.seed_everything(config.seed, verbose=False)
    out = Path(config.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    sam = build_sam(config.backbone, checkpoint=config.init_checkpoint, seed=config.seed)
    train_set, val_set = pretrain_datasets(config, sam.img_size)
    train_loader = _loader(train_set, config.batch_size, True, config.seed)
    total = config.max_steps or config.epochs * len(train_loader)
    module = SamSegmentationModule(sam, config.lr, config.weight_decay, total,
                                   min(config.warmup_steps, total - 1), config.seed)
    slow = bf16_cpu_warning(config.precision, "auto")
    if slow:
        warnings.warn(slow, stacklevel=2)
    trainer = L.Trainer(
        max_epochs=config.epochs if not config.max_steps else -1,
        max_steps=config.max_steps or -1,
        max_time={"minutes": config.max_minutes} if config.max_minutes else None,
        accelerator="cpu" if not torch.cuda.is_available() else "auto",
        devices=1,
        logger=L.pytorch.loggers.CSVLogger(str(out), name="logs", version=""),
        enable_checkpointing=False,
        num_sanity_val_steps=0,
        enable_model_summary=False,
        log_every_n_steps=5,
        precision=config.precision,
    )
    start = time.time()
    trainer.fit(
        module,
        train_dataloaders=train_loader,
        val_dataloaders=_loader(val_set, config.batch_size, False, config.seed),
    )
    info = {
        "epochs_completed": int(trainer.current_epoch),
        "global_step": int(trainer.global_step),
        "minutes": round((time.time() - start) / 60, 2),
    }
    return finish_pretrain(config, module.sam, train_set, val_set, info)


def finish_pretrain(
    config: PretrainConfig, sam: Sam, train_set: Any, val_set: Any, info: dict[str, Any]
) -> dict[str, Any]:
    """BatchNorm recalibration, ``sam.safetensors`` and ``metrics.json`` (mIoU before/after)."""
    import json

    out = Path(config.output_dir)
    sam = sam.cpu().eval()
    before = evaluate_segmentation(sam, val_set, seed=config.seed)
    bn_batches = recalibrate_batchnorm(sam, train_set, config.batch_size)
    path = save_sam(sam, out / "sam.safetensors")
    metrics = {
        "backbone": config.backbone,
        "img_size": sam.img_size,
        "train_samples": len(train_set),
        "val_samples": len(val_set),
        "init_checkpoint": config.init_checkpoint,  # None: trained from random initialisation
        "precision": config.precision,
        **info,
        "batchnorm_recalibration_batches": bn_batches,
        "val_miou_before_batchnorm_recalibration": before,
        "val_miou": evaluate_segmentation(sam, val_set, seed=config.seed),
        "checkpoint": str(path),
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics
