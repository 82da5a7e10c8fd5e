"""Stage 1 of the bundled model's recipe: promptable segmentation pretraining of a SAM backbone.

The paper adapts a SAM that was pretrained on SA-1B. No such weights can be obtained offline, so the
bundled model repeats that step on the simulated data first: the whole SAM (image encoder, prompt
encoder, mask decoder) learns to segment the prompted object from points and boxes; stage 2 then
freezes it and trains GraspSAM's adapter and grasp decoder on top, exactly as with official weights.

Prompts are drawn inside the training step (seeded): each batch picks 1, 3, 5 or 10 foreground points
or the box, so one model serves every prompt type. The loss is BCE + Dice on the low-resolution mask
logits plus an MSE on SAM's IoU head against the measured IoU, as SAM's own recipe combines a mask
loss with an IoU-prediction loss.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from graspsam.modeling.sam import Sam

POINT_CHOICES = (1, 3, 5, 10)


def sample_prompts(
    masks: torch.Tensor, generator: torch.Generator, mode: str
) -> tuple[tuple[torch.Tensor, torch.Tensor] | None, torch.Tensor | None]:
    """Points ``([B, k, 2], [B, k])`` or boxes ``[B, 4]`` (input pixels, XY) from ``[B, S, S]`` masks."""
    b = masks.shape[0]
    if mode == "box":
        boxes = torch.zeros(b, 4)
        for i in range(b):
            ys, xs = torch.nonzero(masks[i] > 0.5, as_tuple=True)
            boxes[i] = torch.stack([xs.min(), ys.min(), xs.max(), ys.max()]).float()
        return None, boxes
    k = int(mode.removesuffix("point"))
    coords = torch.zeros(b, k, 2)
    for i in range(b):
        ys, xs = torch.nonzero(masks[i] > 0.5, as_tuple=True)
        # With replacement: tiny masks still give k points, so batches keep one shape.
        pick = torch.randint(len(ys), (k,), generator=generator)
        coords[i] = torch.stack([xs[pick], ys[pick]], dim=1).float()
    return (coords, torch.ones(b, k, dtype=torch.long)), None


def segmentation_loss(
    logits: torch.Tensor, iou_pred: torch.Tensor, target: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """BCE + Dice on ``[B, 1, h, w]`` logits, MSE of the IoU head against the achieved IoU."""
    target = target.unsqueeze(1) if target.ndim == 3 else target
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
        self, sam: Sam, lr: float = 3e-4, weight_decay: float = 0.01, epochs: int = 10, seed: int = 0
    ) -> None:
        super().__init__()
        self.sam = sam
        self.lr, self.weight_decay, self.epochs, self.seed = lr, weight_decay, epochs, seed
        self._generator = torch.Generator().manual_seed(seed)

    def _step(self, batch: dict[str, Any], generator: torch.Generator) -> tuple[torch.Tensor, dict]:
        masks = batch["mask"]
        modes = [f"{k}point" for k in POINT_CHOICES] + ["box"]
        mode = modes[int(torch.randint(len(modes), (1,), generator=generator))]
        points, boxes = sample_prompts(masks.cpu(), generator, mode)
        if points is not None:
            points = (points[0].to(self.device), points[1].to(self.device))
        if boxes is not None:
            boxes = boxes.to(self.device)
        logits, iou = self.sam(batch["image"], points=points, boxes=boxes, multimask_output=False)
        return segmentation_loss(logits, iou, batch["mask_lowres"].to(logits.dtype))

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
        opt = torch.optim.AdamW(self.sam.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(
            opt, T_max=max(1, self.epochs), eta_min=self.lr / 100
        )
        return {"optimizer": opt, "lr_scheduler": sched}


def save_sam(sam: Sam, path: str | Path) -> Path:
    """Write the SAM state dict as safetensors, in the official key layout (loadable by ``build_sam``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in sam.state_dict().items()}
    save_file(state, str(path), metadata={"backbone": getattr(sam, "backbone_name", "unknown")})
    return path
