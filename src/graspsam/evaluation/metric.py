"""The rectangle success metric of the grasp-detection literature, and Base/New/H accumulation.

The rules (defaults reproduce the GG-CNN lineage's ``calculate_iou_match``, which GraspSAM's
``eval.py`` also uses, so numbers are comparable with the papers):

* **Angle gate.** ``angle_difference`` is taken modulo pi (a parallel-jaw grasp is symmetric), in
  [0, pi/2]. A pair whose difference is **greater than 30 degrees** scores IoU 0; exactly 30 passes,
  as in the reference ``abs((tp - tg + pi/2) % pi - pi/2) > pi/6`` test.
* **IoU.** ``iou="raster"`` (default) is the field's rasterised IoU with scikit-image >= 0.19's fill
  rule (boundary pixels included), ``"raster_halfopen"`` the same with older scikit-image's
  half-open rule, ``"exact"`` the polygon IoU (see :mod:`graspsam.evaluation.iou`).
* **Success of a grasp.** IoU **strictly greater than 0.25** with **any** ground-truth rectangle of
  the prompted object (max over GT).
* **Top-k.** A sample succeeds at k when any of its k best predictions succeeds. No prediction (no
  peak above the decoding threshold) is a failure.
* **Wrong object.** When the detector also returns a mask and the ground-truth mask is known, a
  prediction whose mask has IoU **below 0.5** with the prompted object's mask is counted as
  ``wrong_object`` (a diagnostic: its grasp was likely produced for another object, e.g. an occluder).
  The papers' metric does not look at masks, so by default this does not change success; pass
  ``mask_iou_threshold=0.5`` (``graspsam eval --mask-iou-threshold 0.5``) to fail such predictions
  whatever their grasps. Without a predicted mask nothing is checked (``mask_checked`` stays 0).
* **Base/New/H.** Success rates are percentages per split; ``H = 2 B N / (B + N)``, the harmonic
  mean of the Base and New success rates (0 when either is 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from graspsam.evaluation.iou import rect_iou_exact, rect_iou_raster
from graspsam.structures.grasps import Grasps

IOU_THRESHOLD = 0.25
ANGLE_THRESHOLD_DEG = 30.0
MASK_IOU_THRESHOLD = 0.5
IOU_MODES = ("raster", "raster_halfopen", "exact")


def angle_difference(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    """Absolute angle difference modulo pi, in [0, pi/2] (radians); broadcasts."""
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64) + np.pi / 2) % np.pi - np.pi / 2
    return np.abs(d)


def grasp_iou_matrix(
    pred: Grasps,
    gt: Grasps,
    *,
    iou: str = "raster",
    angle_threshold_deg: float = ANGLE_THRESHOLD_DEG,
) -> np.ndarray:
    """(N_pred, N_gt) IoU with the angle gate applied (pairs beyond the gate are 0)."""
    if iou not in IOU_MODES:
        raise ValueError(f"iou must be one of {IOU_MODES}, got {iou!r}")
    out = np.zeros((len(pred), len(gt)))
    if len(pred) == 0 or len(gt) == 0:
        return out
    gate = angle_difference(pred.angle[:, None], gt.angle[None]) <= np.radians(angle_threshold_deg) + 1e-12
    pc, gc = pred.corners, gt.corners
    # Disjoint bounding boxes cannot overlap: skipping them keeps the rasterised IoU fast.
    pmin, pmax = pc.min(axis=1), pc.max(axis=1)
    gmin, gmax = gc.min(axis=1), gc.max(axis=1)
    overlap = (pmin[:, None] <= gmax[None] + 1).all(-1) & (gmin[None] <= pmax[:, None] + 1).all(-1)
    todo = gate & overlap
    for i in np.flatnonzero(todo.any(axis=1)):
        js = np.flatnonzero(todo[i])
        if iou == "exact":
            out[i, js] = rect_iou_exact(pc[i : i + 1], gc[js])[0]
        else:
            out[i, js] = rect_iou_raster(pc[i : i + 1], gc[js], include_boundary=iou == "raster")[0]
    return out


def grasp_success(
    pred: Grasps,
    gt: Grasps,
    *,
    iou: str = "raster",
    iou_threshold: float = IOU_THRESHOLD,
    angle_threshold_deg: float = ANGLE_THRESHOLD_DEG,
) -> np.ndarray:
    """Per predicted grasp, whether it matches any GT rectangle (IoU > threshold within the gate)."""
    m = grasp_iou_matrix(pred, gt, iou=iou, angle_threshold_deg=angle_threshold_deg)
    if m.shape[1] == 0:
        return np.zeros(len(pred), dtype=bool)
    return m.max(axis=1) > iou_threshold


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two boolean masks of the same shape (0 when both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"mask shapes differ: {a.shape} vs {b.shape}")
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def harmonic_mean(base: float, new: float) -> float:
    """H of the Base and New success rates (the Base/New protocol's summary number)."""
    return 0.0 if base + new <= 0 else 2.0 * base * new / (base + new)


@dataclass
class SampleResult:
    """The scoring of one (image, prompted object) sample."""

    success: dict[int, bool]  # top-k -> success
    best_iou: float  # best gated IoU of the top-1 prediction (0 without predictions)
    n_pred: int
    wrong_object: bool
    mask_iou: float | None


def evaluate_sample(
    pred: Grasps,
    gt: Grasps,
    *,
    top_k: Sequence[int] = (1,),
    pred_mask: np.ndarray | None = None,
    gt_mask: np.ndarray | None = None,
    iou: str = "raster",
    iou_threshold: float = IOU_THRESHOLD,
    angle_threshold_deg: float = ANGLE_THRESHOLD_DEG,
    mask_iou_threshold: float | None = None,
) -> SampleResult:
    """Score one sample. ``pred`` must be ranked best first (``Grasps.sorted()``).

    ``mask_iou_threshold``: when set, a predicted mask with IoU below it fails the sample; ``None``
    (the papers' metric) only reports ``wrong_object`` (mask IoU below ``MASK_IOU_THRESHOLD``).
    """
    kmax = max(top_k)
    head = pred[np.arange(min(kmax, len(pred)))]
    m = grasp_iou_matrix(head, gt, iou=iou, angle_threshold_deg=angle_threshold_deg)
    best_per_pred = m.max(axis=1) if m.shape[1] else np.zeros(len(head))
    ok = best_per_pred > iou_threshold
    best = float(best_per_pred[0]) if len(head) else 0.0
    m_iou = None
    wrong = False
    if pred_mask is not None and gt_mask is not None:
        m_iou = mask_iou(pred_mask, gt_mask)
        wrong = m_iou < (MASK_IOU_THRESHOLD if mask_iou_threshold is None else mask_iou_threshold)
    gate = wrong and mask_iou_threshold is not None
    success = {k: bool(ok[:k].any()) and not gate for k in top_k}
    return SampleResult(success, best, len(pred), wrong, m_iou)


@dataclass
class _Counts:
    n: int = 0
    success: dict[int, int] = field(default_factory=dict)
    no_prediction: int = 0
    wrong_object: int = 0
    mask_checked: int = 0
    mask_iou_sum: float = 0.0


class GraspSuccessMetric:
    """Accumulates success rates per split (torchmetrics-style ``update`` / ``compute`` / ``reset``).

    >>> metric = GraspSuccessMetric(top_k=(1, 5))
    >>> metric.update(pred_grasps, gt_grasps, split="base")  # doctest: +SKIP
    >>> metric.compute()["base"]["success_rate@1"]  # doctest: +SKIP
    """

    def __init__(
        self,
        top_k: Sequence[int] = (1,),
        *,
        iou: str = "raster",
        iou_threshold: float = IOU_THRESHOLD,
        angle_threshold_deg: float = ANGLE_THRESHOLD_DEG,
        mask_iou_threshold: float | None = None,
    ) -> None:
        if not top_k or any(int(k) < 1 for k in top_k):
            raise ValueError(f"top_k must be positive integers, got {top_k!r}")
        if iou not in IOU_MODES:
            raise ValueError(f"iou must be one of {IOU_MODES}, got {iou!r}")
        self.top_k = tuple(sorted({int(k) for k in top_k}))
        self.iou = iou
        self.iou_threshold = iou_threshold
        self.angle_threshold_deg = angle_threshold_deg
        self.mask_iou_threshold = mask_iou_threshold
        self.reset()

    def reset(self) -> None:
        self._counts: dict[str, _Counts] = {}

    def update(
        self,
        pred: Grasps,
        gt: Grasps,
        split: str = "all",
        *,
        pred_mask: np.ndarray | None = None,
        gt_mask: np.ndarray | None = None,
    ) -> SampleResult:
        """Score one sample and add it to ``split`` (e.g. 'base' or 'new'); returns its result."""
        if len(gt) == 0:
            raise ValueError("a sample without ground-truth grasps cannot be scored; skip it upstream")
        res = evaluate_sample(
            pred,
            gt,
            top_k=self.top_k,
            pred_mask=pred_mask,
            gt_mask=gt_mask,
            iou=self.iou,
            iou_threshold=self.iou_threshold,
            angle_threshold_deg=self.angle_threshold_deg,
            mask_iou_threshold=self.mask_iou_threshold,
        )
        c = self._counts.setdefault(split, _Counts(success={k: 0 for k in self.top_k}))
        c.n += 1
        for k, ok in res.success.items():
            c.success[k] += int(ok)
        c.no_prediction += int(res.n_pred == 0)
        c.wrong_object += int(res.wrong_object)
        if res.mask_iou is not None:
            c.mask_checked += 1
            c.mask_iou_sum += res.mask_iou
        return res

    def compute(self) -> dict[str, Any]:
        """Per split: counts and ``success_rate@k`` (percent); with Base and New, also ``H@k``."""
        out: dict[str, Any] = {}
        for split, c in sorted(self._counts.items()):
            entry: dict[str, Any] = {
                "samples": c.n,
                "no_prediction": c.no_prediction,
                "wrong_object": c.wrong_object,
                "mask_checked": c.mask_checked,
                "mean_mask_iou": c.mask_iou_sum / c.mask_checked if c.mask_checked else None,
            }
            for k in self.top_k:
                entry[f"success@{k}"] = c.success[k]
                entry[f"success_rate@{k}"] = 100.0 * c.success[k] / c.n if c.n else 0.0
            out[split] = entry
        if "base" in out and "new" in out:
            out["H"] = {
                f"H@{k}": harmonic_mean(out["base"][f"success_rate@{k}"], out["new"][f"success_rate@{k}"])
                for k in self.top_k
            }
        out["settings"] = {
            "iou": self.iou,
            "iou_threshold": self.iou_threshold,
            "angle_threshold_deg": self.angle_threshold_deg,
            "mask_iou_threshold": self.mask_iou_threshold,
            "top_k": list(self.top_k),
        }
        return out
