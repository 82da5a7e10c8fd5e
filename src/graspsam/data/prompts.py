"""Seeded prompt sampling from ground-truth masks, so evaluations are repeatable.

GraspSAM's reference draws 10 foreground points with ``torch.randperm`` at every forward, without a
seed, so two evaluations of one checkpoint differ. Here a prompt depends only on
``(seed, sample index)``: the same sample gets the same prompt in every run, in any order, in any
worker process.

Modes (:data:`graspsam.structures.prompts.PromptKind`): ``'1point'``, ``'3points'``, ``'5points'``,
``'10points'`` (k foreground pixels drawn uniformly
without replacement), ``'box'`` (the mask's tight box, inclusive pixel indices, as
``masks_to_boxes`` gives), ``'mixed'`` (the box plus ``mixed_points`` points). Points are
(x = column, y = row) pixel indices with label 1, as the reference feeds them to SAM.

A mask with fewer foreground pixels than k is sampled *with replacement* (so every prompt has k
points and batches stack); the prompt's ``meta['with_replacement']`` says so and a warning is
issued. An empty mask raises :class:`PromptError`: there is nothing to prompt.
"""

from __future__ import annotations

import warnings

import numpy as np

from graspsam.structures.prompts import PROMPT_KINDS, Prompt, PromptError, clicks_of, prompt_kind

PROMPT_MODES = tuple(k for k in PROMPT_KINDS if k != "text")  # a mask gives clicks or a box, not a name


def mask_box(mask: np.ndarray) -> np.ndarray:
    """Tight XYXY box of a non-empty mask, inclusive pixel indices (x_max = last column)."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        raise PromptError("cannot build a box prompt from an empty mask")
    return np.array([cols[0], rows[0], cols[-1], rows[-1]], dtype=np.float32)


class PromptSampler:
    """``PromptSampler('10points', seed=0)(mask, index)`` -> :class:`Prompt`."""

    def __init__(self, mode: str = "10points", seed: int = 0, mixed_points: int = 1) -> None:
        mode = prompt_kind(mode)
        if mode not in PROMPT_MODES:
            raise ValueError(f"unknown prompt mode {mode!r}; choose from {', '.join(PROMPT_MODES)}")
        if mixed_points < 1:
            raise ValueError(f"mixed_points must be >= 1, got {mixed_points}")
        self.mode = mode
        self.seed = int(seed)
        self.mixed_points = mixed_points

    @property
    def num_points(self) -> int:
        if self.mode == "box":
            return 0
        if self.mode == "mixed":
            return self.mixed_points
        return clicks_of(self.mode)  # type: ignore[arg-type]

    def rng(self, index: int) -> np.random.Generator:
        # A fresh stream per (seed, index): independent of the order samples are visited in.
        return np.random.default_rng([self.seed, int(index)])

    def __call__(self, mask: np.ndarray, index: int) -> Prompt:
        mask = np.asarray(mask, dtype=bool)
        if mask.ndim != 2:
            raise PromptError(f"mask must be (H, W), got shape {mask.shape}")
        rows, cols = np.nonzero(mask)
        if len(rows) == 0:
            raise PromptError(f"sample {index}: the ground-truth mask is empty, no prompt can be drawn")
        meta = {"mode": self.mode, "seed": self.seed, "index": int(index), "with_replacement": False}
        box = mask_box(mask) if self.mode in ("box", "mixed") else None
        k = self.num_points
        coords = None
        if k:
            rng = self.rng(index)
            replace = len(rows) < k
            if replace:
                meta["with_replacement"] = True
                warnings.warn(
                    f"sample {index}: mask has {len(rows)} pixels, fewer than {k} points; sampling with "
                    "replacement",
                    stacklevel=2,
                )
            pick = rng.choice(len(rows), size=k, replace=replace)
            coords = np.stack([cols[pick], rows[pick]], axis=1).astype(np.float32)
        return Prompt(
            point_coords=coords,
            point_labels=None if coords is None else np.ones(k, np.int64),
            box=box,
            meta=meta,
        )
