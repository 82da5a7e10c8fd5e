"""GraspSAM's training loss, as the paper states it (Eqs. 1-2), with every term safe on empty masks.

``L = lambda_1 * L_mask + lambda_2 * L_grasp`` with lambda_1 = 2, lambda_2 = 1, and for each grasp map
k in (quality, cos 2θ, sin 2θ, width): ``L_k = lambda_3 * MSE_fg + lambda_4 * MSE_bg`` where fg/bg is
the ground-truth object mask, lambda_3 = 1, lambda_4 = 0.01.

``loss.geometry_region="grasp"`` (not the paper's) supervises cos, sin and width only on the pixels a
ground-truth grasp fills (quality target >= 0.5), weighted lambda_3; quality keeps the mask weighting.
``loss.width_under_weight=k`` (not the paper's) counts a width error k times where the predicted
opening is narrower than the target's.
``loss.quality_rank_weight=r`` (not the paper's) adds ``r * L_rank``, a listwise ranking term on the
quality map (:func:`quality_rank_loss`).

Deviations from the official code, on purpose: the weights follow the paper (the code put 2 on the grasp
term and 1 on the mask term); ``L_mask`` is MSE between sigmoid(logits) and the mask as the paper says,
with the code's Dice + BCE selectable; a mean over an empty selection counts 0 instead of NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from graspsam.training.config import GEOMETRY_REGIONS, LossConfig

GRASP_KEYS = ("quality", "angle_cos", "angle_sin", "width")


def masked_mse(
    pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor, under_weight: float = 1.0
) -> torch.Tensor:
    """Per-item mean squared error over the pixels where ``weight`` is 1; 0 where none are selected.

    Shapes ``[N, H, W]``; returns ``[N]``. The clamp on the count is the empty-mask guard. Errors where
    ``pred < target`` count ``under_weight`` times (an asymmetric, expectile loss when it is not 1).
    """
    se = (pred - target).square() * weight
    if under_weight != 1.0:
        se = torch.where(pred < target, under_weight * se, se)
    count = weight.flatten(1).sum(1)
    return se.flatten(1).sum(1) / count.clamp_min(1.0)


def quality_rank_loss(quality: torch.Tensor, positive: torch.Tensor, temperature: float) -> torch.Tensor:
    """Per-item ``-log P(top pixel is a positive)`` under ``softmax(quality / temperature)`` over the map.

    ``quality`` and ``positive`` are ``[N, H, W]``; returns ``[N]``, 0 for an item with no positive pixel
    (nothing to rank towards). The decoder executes the highest quality peak; the MSE on a flat 0/1 target
    asks every grasp pixel for 1 but does not ask the top one to be a grasp pixel.
    """
    scores = quality.flatten(1).float() / temperature
    pos = positive.flatten(1) > 0.5
    has_pos = pos.any(1, keepdim=True)
    # An item without positives ranks over the whole map against itself: exactly 0, gradient included
    # (a -inf fill there would send NaN through logsumexp's backward).
    pos = pos | ~has_pos
    log_all = torch.logsumexp(scores, dim=1)
    log_pos = torch.logsumexp(scores.masked_fill(~pos, float("-inf")), dim=1)
    return log_all - log_pos


def dice_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Soft Dice with +1 smoothing (the official form), per item ``[N]``; an empty target gives 0 loss
    only when the prediction is empty too, never NaN."""
    p = logits.sigmoid().flatten(1)
    t = target.flatten(1)
    return 1.0 - (2.0 * (p * t).sum(1) + 1.0) / (p.sum(1) + t.sum(1) + 1.0)


def _resize_like(x: torch.Tensor, size: tuple[int, int], mode: str) -> torch.Tensor:
    # Targets may come at another resolution than the model output (e.g. masks at S): bring them to
    # the output's. Nearest for masks keeps them binary; bilinear for maps as the official code did.
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    lead = x.shape[:-2]
    x = x.reshape(-1, 1, *x.shape[-2:]).float()
    if mode == "nearest":
        y = F.interpolate(x, size=size, mode="nearest")
    else:
        y = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
    return y.reshape(*lead, *size)


@dataclass
class LossOutput:
    total: torch.Tensor
    terms: dict[str, torch.Tensor]  # detached scalars, for logging


class GraspLoss(torch.nn.Module):
    """``forward(pred, target)`` with ``pred`` a ``GraspOutput`` (fields ``[B, P, h, w]``; ``mask`` may be
    None for the baselines) and ``target`` a dict with ``mask``, ``quality``, ``angle_cos``,
    ``angle_sin``, ``width`` shaped ``[B, P, H, W]`` (or ``[B, H, W]`` for one prompt per image)."""

    def __init__(self, config: LossConfig | None = None) -> None:
        super().__init__()
        self.config = config or LossConfig()
        if self.config.mask_loss not in ("mse", "dice_bce"):
            raise ValueError(f"loss.mask_loss must be mse or dice_bce, got {self.config.mask_loss!r}")
        if self.config.geometry_region not in GEOMETRY_REGIONS:
            raise ValueError(f"loss.geometry_region must be one of {GEOMETRY_REGIONS}, "
                             f"got {self.config.geometry_region!r}")

    def forward(self, pred: object, target: dict[str, torch.Tensor]) -> LossOutput:
        cfg = self.config
        quality = pred.quality
        size = tuple(quality.shape[-2:])
        lead = quality.shape[:-2]

        def flat(x: torch.Tensor, mode: str) -> torch.Tensor:
            x = _resize_like(x, size, mode).to(quality.dtype)
            if x.shape[:-2] != lead:
                x = x.reshape(*lead, *size) if x.numel() == quality.numel() else x.expand(*lead, *size)
            return x.reshape(-1, *size)

        fg = (flat(target["mask"], "nearest") > 0.5).to(quality.dtype)
        bg = 1.0 - fg
        terms: dict[str, torch.Tensor] = {}
        weights = {
            "quality": cfg.quality_weight,
            "angle_cos": cfg.cos_weight,
            "angle_sin": cfg.sin_weight,
            "width": cfg.width_weight,
        }
        grasp = quality.new_zeros(())
        on_grasp = None
        grasp_pixels = None
        if cfg.geometry_region == "grasp" or cfg.quality_rank_weight > 0:
            # >= 0.5: where targets come resized, edge pixels blend a grasp's angle with the fill value
            # (angle 0, width 0); only pixels mostly inside a grasp teach its geometry or its rank.
            grasp_pixels = flat(target["quality"], "bilinear").float() >= 0.5
        if cfg.geometry_region == "grasp":
            on_grasp = grasp_pixels.float()
        for key in GRASP_KEYS:
            p = getattr(pred, key).reshape(-1, *size).float()
            t = flat(target[key], "bilinear").float()
            under = cfg.width_under_weight if key == "width" else 1.0
            if key != "quality" and on_grasp is not None:
                per_item = cfg.fg_weight * masked_mse(p, t, on_grasp, under)
            else:
                per_item = cfg.fg_weight * masked_mse(p, t, fg.float(), under) + cfg.bg_weight * masked_mse(
                    p, t, bg.float(), under
                )
            term = per_item.mean()
            terms[f"grasp_{key}"] = term.detach()
            grasp = grasp + weights[key] * term
        if cfg.quality_rank_weight > 0:
            rank = quality_rank_loss(quality.reshape(-1, *size), grasp_pixels, cfg.quality_rank_temperature)
            terms["grasp_rank"] = rank.mean().detach()
            grasp = grasp + cfg.quality_rank_weight * rank.mean()
        total = cfg.grasp_weight * grasp
        terms["grasp"] = grasp.detach()

        mask_logits = getattr(pred, "mask", None)
        if mask_logits is not None and cfg.mask_weight > 0:
            logits = mask_logits.reshape(-1, *mask_logits.shape[-2:]).float()
            m = fg.float() if logits.shape[-2:] == size else flat(target["mask"], "nearest").float()
            if logits.shape[-2:] != m.shape[-2:]:
                m = (_resize_like(m, tuple(logits.shape[-2:]), "nearest") > 0.5).float()
            if cfg.mask_loss == "mse":
                mask = F.mse_loss(logits.sigmoid(), m)
            else:
                mask = dice_loss(logits, m).mean() + F.binary_cross_entropy_with_logits(logits, m)
            terms["mask"] = mask.detach()
            total = total + cfg.mask_weight * mask
        terms["total"] = total.detach()
        return LossOutput(total=total, terms=terms)
