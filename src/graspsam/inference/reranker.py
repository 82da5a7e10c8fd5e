"""Rerank grasps by a learned outcome model, from a depth image and the camera's focal length.

GraspSAM (or any detector) answers a prompt with a mask and ranked grasps. :class:`GraspReranker`
first cuts the mask where the depth jumps, keeping the parts the prompt points at
(:mod:`graspsam.inference.depth_cut`), turns it into candidates (rectangles sampled over the mask by
the annotator's own sampler, :mod:`graspsam.inference.candidates`, plus the detector's grasps, each
also fitted to the mask's extent), puts last those whose finger pads would land on something
(:func:`fingers_blocked`) or that are centred off the mask, and orders the rest by the success
probability of a :class:`~graspsam.modeling.grasp_outcome.GraspOutcomeNet`::

    reranker = GraspReranker()                      # the bundled grasp_outcome_default
    predictor.set_image(rgb, depth=depth_m)
    res = predictor.predict(point_coords=[[x, y]], point_labels=[1], top_k=10)
    best = reranker.rerank(res.grasps, res.mask, depth_m, K, prompt=res.prompt)  # quality = P(lift)

:class:`RerankedDetector` does the same behind the ``GraspDetector`` protocol, so ``graspsam sim eval
--model-arg rerank=grasp_outcome_default`` reranks any detector (GraspSAM, the baselines).
Sampling is seeded: the same inputs give the same grasps.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from graspsam.inference.candidates import CandidateConfig, fit_to_mask, sample_grasps_on_mask
from graspsam.inference.depth_cut import DEFAULT_DEPTH_STEP, cut_mask_at_depth_steps
from graspsam.inference.detector import GraspDetector, GraspPrediction, GroundTruth
from graspsam.inference.poses import CameraIntrinsics
from graspsam.modeling.grasp_outcome import (
    DEFAULT_OUTCOME_MODEL,
    GraspOutcomeNet,
    fingers_blocked,
    grasp_crops,
    load_grasp_outcome,
    prompt_points,
)
from graspsam.structures.grasps import Grasps
from graspsam.structures.prompts import Prompt

# How many of the detector's own grasps the reranker asks for and considers.
DETECTOR_TOP_K = 10


def detector_top_k(top_k: int) -> int:
    """How many grasps to ask the detector for when ``top_k`` reranked ones are wanted: the reranker
    also weighs the detector's own best ``DETECTOR_TOP_K``."""
    return max(int(top_k), DETECTOR_TOP_K)


class GraspReranker:
    """Candidates over the mask and the detector's grasps, ordered by a grasp-outcome model.

    Args:
        model: a :class:`GraspOutcomeNet`, or a bundled name / file for :func:`load_grasp_outcome`.
        candidates: rectangles sampled over the mask per call.
        seed: the sampler's seed (each call starts from it, so answers are reproducible).
        clearance: metres added to the mask's extent when a detector grasp is fitted to the mask.
        depth_step: the mask is first cut at depth jumps larger than this (metres between adjacent
            pixels) and only the parts the prompt points at are kept
            (:func:`~graspsam.inference.depth_cut.cut_mask_at_depth_steps`); ``None`` keeps the
            detector's mask as it is.
    """

    def __init__(self, model: GraspOutcomeNet | str | Path = DEFAULT_OUTCOME_MODEL, *, candidates: int = 64,
                 seed: int = 0, clearance: float = 0.02, depth_step: float | None = DEFAULT_DEPTH_STEP,
                 device: str | torch.device = "cpu") -> None:
        if candidates < 0:
            raise ValueError(f"candidates must be >= 0, got {candidates}")
        if depth_step is not None and not (np.isfinite(depth_step) and depth_step > 0):
            raise ValueError(f"depth_step must be positive or None, got {depth_step}")
        self.depth_step = depth_step
        self.model = model if isinstance(model, GraspOutcomeNet) else load_grasp_outcome(model, device=device)
        self.name = type(model).__name__ if isinstance(model, GraspOutcomeNet) else str(model)
        self.model.eval()
        self.candidates = int(candidates)
        self.seed = int(seed)
        self.clearance = float(clearance)
        cfg = self.model.config
        self.sampling = CandidateConfig(max_opening=cfg.max_opening, finger_width=cfg.finger_width)

    def rerank(self, grasps: Grasps, mask: np.ndarray | None, depth: np.ndarray, intrinsics: Any,
               top_k: int | None = None, prompt: Any = None) -> Grasps:
        """The candidates, best first: unblocked ones by success probability (their ``quality``), then
        the blocked ones (quality 0). ``depth`` in metres (``poses.depth_to_metres``), ``intrinsics``
        anything :meth:`CameraIntrinsics.from_any` takes (a 3 x 3 K, ``(fx, fy, cx, cy)``, ...);
        ``prompt`` (a :class:`Prompt` or its dict) is what the user clicked or boxed: it selects the
        mask's parts (``depth_step``), and a model with a prompt channel reads it. The grasps are
        placed on :meth:`target_mask`'s mask."""
        return self.rerank_on_mask(grasps, mask, depth, intrinsics, top_k, prompt)[0]

    def rerank_on_mask(self, grasps: Grasps, mask: np.ndarray | None, depth: np.ndarray, intrinsics: Any,
                       top_k: int | None = None, prompt: Any = None) -> tuple[Grasps, np.ndarray]:
        """:meth:`rerank`'s grasps and the mask they were placed on (:meth:`target_mask`'s)."""
        focal = CameraIntrinsics.from_any(intrinsics).fx
        depth = _as_2d(depth)
        target = self.target_mask(mask, depth, prompt)
        return self._ranked(grasps, target, depth, focal, top_k, prompt), target

    def _ranked(self, grasps: Grasps, target: np.ndarray, depth: np.ndarray, focal: float,
                top_k: int | None, prompt: Any) -> Grasps:
        points = None
        if self.model.config.prompt_channel:
            if prompt is None:
                raise ValueError("this outcome model reads the prompt: pass prompt= (the clicks or box "
                                 "the mask and grasps came from)")
            points = _prompt_location(_as_prompt(prompt), target)
        parts = [grasps]
        if target.any():
            cfg = self.model.config
            parts = [sample_grasps_on_mask(target, depth, focal, self.candidates,
                                           np.random.default_rng(self.seed), self.sampling),
                     fit_to_mask(grasps, target, depth, focal, self.clearance, cfg.max_opening), grasps]
        parts = [g for g in parts if len(g)]
        if not parts:
            return Grasps.empty()
        cands = Grasps.concatenate(parts)
        crops = grasp_crops(depth, target, cands, focal, self.model.config, points)
        blocked = fingers_blocked(crops, self.model.config).numpy()
        if target.any():
            # A grasp centred off the target closes on something else: the model, trained on grasps
            # centred on their object, can rate it highly all the same.
            blocked |= ~_on_mask(target, cands.center)
        prob = self.model.predict_proba(crops)
        score = np.where(blocked, 0.0, prob)
        # Stable order: unblocked before blocked, then by probability, then candidate order.
        order = np.lexsort((np.arange(len(cands)), -prob, blocked))
        ranked = cands[order]
        ranked = Grasps(ranked.center, ranked.angle, ranked.width, ranked.jaw, score[order].astype(float))
        return ranked[:top_k] if top_k is not None else ranked

    def rerank_result(self, result: Any, depth: np.ndarray, intrinsics: Any, top_k: int | None = None) -> Any:
        """A :class:`~graspsam.inference.results.GraspResult` with its grasps reranked (top ``top_k``)
        and its mask the one they were placed on (:meth:`target_mask`); ``depth`` in metres."""
        grasps, mask = self.rerank_on_mask(result.grasps, result.mask, depth, intrinsics, top_k,
                                           result.prompt)
        return dataclasses.replace(result, grasps=grasps, mask=mask)

    def target_mask(self, mask: np.ndarray | None, depth: np.ndarray, prompt: Any = None) -> np.ndarray:
        """The mask the grasps are placed on: ``mask`` cut at depth steps (``depth_step``), or as it is;
        all False for ``None``."""
        depth = _as_2d(depth)
        if mask is None:
            return np.zeros(depth.shape[:2], dtype=bool)
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != depth.shape[:2]:
            raise ValueError(f"mask shape {mask.shape} does not match the depth {depth.shape}")
        if self.depth_step is None:
            return mask
        return cut_mask_at_depth_steps(mask, depth, prompt, self.depth_step)


def _on_mask(mask: np.ndarray, centers: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    cols = np.floor(centers[:, 0]).astype(int)
    rows = np.floor(centers[:, 1]).astype(int)
    inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    out = np.zeros(len(centers), dtype=bool)
    out[inside] = mask[rows[inside], cols[inside]]
    return out


def _as_prompt(prompt: Any) -> Prompt:
    return prompt if isinstance(prompt, Prompt) else Prompt(**prompt)


def _prompt_location(prompt: Prompt, mask: np.ndarray) -> np.ndarray:
    """Where the prompt points: its clicks or box centre; a text prompt (which the detector grounded
    itself) the centroid of the mask it gave."""
    if prompt.point_coords is None and prompt.box is None and mask.any():
        ys, xs = np.nonzero(mask)
        return np.array([[xs.mean() + 0.5, ys.mean() + 0.5]])
    return prompt_points(prompt)


def _as_2d(depth: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth)
    return depth[..., 0] if depth.ndim == 3 and depth.shape[2] == 1 else depth


class RerankedDetector:
    """A :class:`GraspDetector` whose grasps a :class:`GraspReranker` reorders (needs depth and K)."""

    def __init__(self, detector: GraspDetector, reranker: GraspReranker) -> None:
        self.detector = detector
        self.reranker = reranker
        self.name = f"{getattr(detector, 'name', type(detector).__name__)}+rerank"
        self.uses_ground_truth = bool(getattr(detector, "uses_ground_truth", False))

    def predict(
        self,
        image: np.ndarray,
        prompts: list[Prompt],
        *,
        depth: np.ndarray | None = None,
        intrinsics: np.ndarray | None = None,
        ground_truth: list[GroundTruth] | None = None,
        top_k: int = 1,
    ) -> list[GraspPrediction]:
        if depth is None or intrinsics is None:
            raise ValueError("reranking needs the depth image (metres) and the camera intrinsics; "
                             f"got depth={'set' if depth is not None else None}, "
                             f"intrinsics={'set' if intrinsics is not None else None}")
        preds = self.detector.predict(image, prompts, depth=depth, intrinsics=intrinsics,
                                      ground_truth=ground_truth, top_k=detector_top_k(top_k))
        out = []
        for p, prompt in zip(preds, prompts):
            grasps, mask = self.reranker.rerank_on_mask(p.grasps, p.mask, depth, intrinsics, top_k, prompt)
            out.append(GraspPrediction(grasps=grasps, mask=None if p.mask is None else mask,
                                       timings=dict(p.timings)))
        return out
