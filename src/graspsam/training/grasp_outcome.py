"""Train a grasp-outcome model (:mod:`graspsam.modeling.grasp_outcome`) on the simulator's trials.

Every object ``graspsam sim generate`` writes in the Grasp-Anything layout keeps its trials: the
successful rectangles in ``grasp_label_positive/`` and the failed ones in ``grasp_label_negative/``,
with the scene's metric depth (``depth/``) and camera (``camera/``). Each trial becomes one crop
(:func:`grasp_crops`, the object's true mask) and its outcome the label; the model is trained with
binary cross-entropy, the crops flipped along and across the closing axis at random (the gripper is
symmetric), and the epoch with the best validation ROC AUC is kept::

    python -c "from graspsam.training.grasp_outcome import OutcomeTrainConfig, train_grasp_outcome; \\
               train_grasp_outcome(OutcomeTrainConfig.from_yaml('configs/default_model/outcome.yaml'))"

Training uses the dataset's ``train`` split and validation its ``val`` split (``data/splits.py``);
``test`` roots are scored whole, for the record, and never used for a choice.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.ndimage import binary_dilation
from torch.nn import functional as F

from graspsam.data.errors import DatasetError
from graspsam.data.grasp_anything import parse_grasp_anything_rows
from graspsam.data.io import read_camera_intrinsics, read_npy, read_pt_tensor, read_rgb, read_tiff
from graspsam.inference.depth_cut import DEFAULT_DEPTH_STEP, cut_mask_at_depth_steps
from graspsam.modeling.grasp_outcome import (
    GraspOutcomeConfig,
    GraspOutcomeNet,
    grasp_crops,
    prompt_points,
    save_grasp_outcome,
)
from graspsam.sim.evaluate import mask_prompt, prompt_clicks
from graspsam.structures.grasps import Grasps
from graspsam.utils.config import check_keys

BLEED_PX = 4  # a neighbour within this many pixels of the object's mask "touches" it


@dataclasses.dataclass
class OutcomeTrainConfig:
    train: list[str]  # Grasp-Anything-layout roots written by `graspsam sim generate`
    test: list[str] = dataclasses.field(default_factory=list)  # scored whole (split "all")
    output: str = "runs/grasp_outcome/grasp_outcome.safetensors"
    epochs: int = 15
    batch_size: int = 128
    lr: float = 2e-3  # the one-cycle schedule's peak
    weight_decay: float = 1e-4
    seed: int = 0
    width: int = 32
    cells: int = 48
    threads: int | None = None  # torch threads (None: torch's default)
    prompt_channel: bool = False  # the model also sees the prompt's clicks (GraspOutcomeConfig)
    # The prompt of each object (for the prompt channel and the predicted masks), one kind drawn per
    # object, seeded: "points<N>" (N clicks on the mask, "point1" for one) or "box" (its bounding box).
    prompts: list[str] = dataclasses.field(default_factory=lambda: ["10points"])
    mask_model: str | None = None  # a GraspSAM (name or path) whose masks give a second view
    # The predicted masks are cut at depth steps as the reranker cuts them (None: as predicted).
    depth_step: float | None = DEFAULT_DEPTH_STEP
    bleed_negatives: bool = False  # a third view: masks spread onto a touching neighbour

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OutcomeTrainConfig:
        check_keys(cls, data, "grasp-outcome training")
        config = cls(**data)
        if not config.train:
            raise ValueError("grasp-outcome training: 'train' is empty; give dataset roots")
        if config.epochs < 1 or config.batch_size < 1:
            raise ValueError("grasp-outcome training: epochs and batch_size must be >= 1")
        if config.lr <= 0:
            raise ValueError(f"grasp-outcome training: lr must be > 0, got {config.lr}")
        if not config.prompts:
            raise ValueError("grasp-outcome training: 'prompts' is empty; give prompt kinds, e.g. [10points]")
        for kind in config.prompts:
            try:
                prompt_clicks(kind)
            except ValueError as exc:
                raise ValueError(f"grasp-outcome training: {exc}") from None
        if config.depth_step is not None and not config.depth_step > 0:
            raise ValueError(f"grasp-outcome training: depth_step must be > 0 or null, "
                             f"got {config.depth_step}")
        return config

    @classmethod
    def from_yaml(cls, path: str | Path, overrides: dict[str, Any] | None = None) -> OutcomeTrainConfig:
        from graspsam.training.config import read_yaml_mapping

        return cls.from_dict({**read_yaml_mapping(path, "grasp-outcome config"), **(overrides or {})})


@dataclasses.dataclass
class Trials:
    crops: torch.Tensor  # [N, channels, cells, cells] float16
    labels: torch.Tensor  # [N] float32, 1 = lifted
    objects: int
    views: dict[str, int] = dataclasses.field(default_factory=dict)  # crops per mask view

    def __len__(self) -> int:
        return len(self.labels)


def _scene_camera(root: Path, sha: str) -> tuple[np.ndarray, float]:
    depth_file, camera_file = root / "depth" / f"{sha}.tiff", root / "camera" / f"{sha}.json"
    focal = float(read_camera_intrinsics(camera_file)[0, 0])
    return read_tiff(depth_file).astype(np.float32), focal


def _read_grasps(path: Path) -> Grasps:
    return parse_grasp_anything_rows(read_pt_tensor(path), path)[0]


def collect_trials(root: str | Path, split: str, config: GraspOutcomeConfig, *,
                   prompts: tuple[str, ...] | list[str] = ("10points",), predictor: Any = None,
                   depth_step: float | None = DEFAULT_DEPTH_STEP, bleed: bool = False,
                   seed: int = 0) -> Trials:
    """The trials of one Grasp-Anything-layout root's ``split`` as crops and outcomes.

    Each object gets a seeded prompt of one of the ``prompts`` kinds, drawn as sim eval draws it
    (:func:`graspsam.sim.evaluate.mask_prompt`); the prompt channel shows it. Every trial is cropped
    with the object's true mask. With ``predictor`` (a ``GraspPredictor``) every trial is cropped a
    second time with the mask it predicts for that prompt, cut at ``depth_step`` as the reranker cuts
    it: the mask the reranker sees at test time. With ``bleed`` a third view imitates a mask that
    spread onto a touching neighbour: the two true masks united, the object's own trials as they are
    and the neighbour's successful grasps as failures (they lift the wrong object).
    """
    from graspsam.data import build_dataset

    kinds = list(prompts)
    for kind in kinds:
        prompt_clicks(kind)
    root = Path(root)
    dataset = build_dataset("grasp-anything", root, split=split)
    by_scene: dict[str, list[Any]] = {}
    for record in dataset.records:
        by_scene.setdefault(record.key.rpartition("_")[0], []).append(record)
    crops, labels = [], []
    views = {"true": 0, "predicted": 0, "bleed": 0}

    def add(view: str, depth: np.ndarray, mask: np.ndarray, grasps: Grasps, outcome: float, focal: float,
            points: np.ndarray) -> None:
        if len(grasps):
            crops.append(grasp_crops(depth, mask, grasps, focal, config, points).half())
            labels.append(torch.full((len(grasps),), outcome))
            views[view] += len(grasps)

    for n, (sha, records) in enumerate(by_scene.items()):
        depth, focal = _scene_camera(root, sha)
        truths, wins, fails, object_prompts = [], [], [], []
        for record in records:
            truths.append(read_npy(record.files["mask"]).astype(bool))
            wins.append(_read_grasps(record.files["grasps"]))
            neg = root / "grasp_label_negative" / f"{record.key}.pt"  # absent: every trial succeeded
            fails.append(_read_grasps(neg) if neg.is_file() else Grasps.empty())
            index = int(record.key.rpartition("_")[2])
            # The kind is drawn from a stream of its own: the clicks do not depend on the list.
            kind = kinds[0] if len(kinds) == 1 else kinds[int(np.random.default_rng([seed, n, index, 2])
                                                                 .integers(len(kinds)))]
            object_prompts.append(mask_prompt(truths[-1], kind, np.random.default_rng([seed, n, index])))
        predicted = None
        if predictor is not None:
            predictor.set_image(read_rgb(root / "image" / f"{sha}.jpg"))
            predicted = []
            for r, prompt in zip(predictor.predict_batch(object_prompts), object_prompts):
                mask = r.mask.astype(bool)
                predicted.append(mask if depth_step is None else
                                 cut_mask_at_depth_steps(mask, depth, prompt, depth_step))
        for k, prompt in enumerate(object_prompts):
            points = prompt_points(prompt)
            masks = [("true", truths[k])] + ([("predicted", predicted[k])] if predicted is not None else [])
            for view, mask in masks:
                add(view, depth, mask, wins[k], 1.0, focal, points)
                add(view, depth, mask, fails[k], 0.0, focal, points)
            if bleed:
                grown = binary_dilation(truths[k], iterations=BLEED_PX)
                near = [j for j in range(len(records))
                        if j != k and len(wins[j]) and (grown & truths[j]).any()]
                if near:
                    j = near[int(np.random.default_rng([seed, n, k, 1]).integers(len(near)))]
                    union = truths[k] | truths[j]
                    add("bleed", depth, union, wins[k], 1.0, focal, points)
                    add("bleed", depth, union, fails[k], 0.0, focal, points)
                    add("bleed", depth, union, wins[j], 0.0, focal, points)
    if not labels:
        raise DatasetError(f"{root} ({split}) holds no trials", root)
    out = Trials(torch.cat(crops), torch.cat(labels), len(dataset.records), views)
    if out.labels.min() == out.labels.max():
        raise DatasetError(f"{root} ({split}): every trial has the same outcome; the outcome model needs "
                           "the failed trials (grasp_label_negative/) as well as the successes", root)
    return out


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (ties counted half), NaN when one class is absent."""
    scores, labels = np.asarray(scores, dtype=np.float64), np.asarray(labels) > 0.5
    n1, n0 = int(labels.sum()), int((~labels).sum())
    if not n1 or not n0:
        return float("nan")
    order = np.argsort(scores, kind="mergesort")
    ranks = np.empty(len(scores))
    sorted_scores = scores[order]
    # Average ranks over ties.
    _, first, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    avg = first + (counts + 1) / 2.0
    ranks[order] = np.repeat(avg, counts)
    return float((ranks[labels].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def _flip(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    along = torch.rand(len(x), generator=gen) < 0.5
    across = torch.rand(len(x), generator=gen) < 0.5
    x = torch.where(along[:, None, None, None], x.flip(3), x)
    return torch.where(across[:, None, None, None], x.flip(2), x)


def train_grasp_outcome(config: OutcomeTrainConfig) -> dict[str, Any]:
    """Train, keep the best validation epoch, write ``config.output`` and ``metrics.json`` beside it."""
    if config.threads:
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    t0 = time.perf_counter()
    model_config = GraspOutcomeConfig(width=config.width, cells=config.cells,
                                      prompt_channel=config.prompt_channel)
    predictor = None
    if config.mask_model:
        from graspsam.inference.predictor import GraspPredictor

        predictor = GraspPredictor.from_pretrained(config.mask_model)
    views = {"prompts": config.prompts, "predictor": predictor, "depth_step": config.depth_step,
             "bleed": config.bleed_negatives, "seed": config.seed}

    def gather(roots: list[str], split: str) -> Trials:
        parts = [collect_trials(r, split, model_config, **views) for r in roots]
        counts = {k: sum(p.views.get(k, 0) for p in parts) for k in parts[0].views}
        return Trials(torch.cat([p.crops for p in parts]), torch.cat([p.labels for p in parts]),
                      sum(p.objects for p in parts), counts)

    train, val = gather(config.train, "train"), gather(config.train, "val")
    # Test sets: true masks only, the trials as the annotator tried them.
    tests = {str(r): collect_trials(r, "all", model_config, prompts=config.prompts, seed=config.seed)
             for r in config.test}
    print(f"grasp-outcome trials: {len(train)} train ({float(train.labels.mean()):.1%} lifted), "
          f"{len(val)} val, " + ", ".join(f"{len(v)} in {k}" for k, v in tests.items()), flush=True)
    model = GraspOutcomeNet(model_config)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    steps_per_epoch = math.ceil(len(train) / config.batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, config.lr,
                                                   total_steps=config.epochs * steps_per_epoch)
    gen = torch.Generator().manual_seed(config.seed)
    history, best_auc, best_state, best_epoch = [], -math.inf, None, -1
    for epoch in range(config.epochs):
        model.train()
        order = torch.randperm(len(train), generator=gen)
        total = 0.0
        for i in range(0, len(train), config.batch_size):
            idx = order[i:i + config.batch_size]
            if len(idx) < 2:  # BatchNorm needs two samples
                continue
            loss = F.binary_cross_entropy_with_logits(model(_flip(train.crops[idx].float(), gen)),
                                                      train.labels[idx])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            schedule.step()
            total += float(loss.detach()) * len(idx)
        val_auc = roc_auc(model.predict_proba(val.crops), val.labels.numpy())
        history.append({"epoch": epoch, "train_loss": total / len(train), "val_auc": val_auc})
        print(f"grasp-outcome epoch {epoch + 1}/{config.epochs}: train loss {total / len(train):.4f}, "
              f"val AUC {val_auc:.3f} ({(time.perf_counter() - t0) / 60:.1f} min)", flush=True)
        if val_auc > best_auc:
            best_auc, best_epoch = val_auc, epoch
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    assert best_state is not None  # epochs >= 1 and a finite AUC (both classes are present)
    model.load_state_dict(best_state)
    metrics = {
        "trials": {"train": len(train), "val": len(val), **{k: len(v) for k, v in tests.items()}},
        "views": {"train": train.views, "val": val.views},
        "success_share": {"train": float(train.labels.mean()), "val": float(val.labels.mean())},
        "objects": {"train": train.objects, "val": val.objects},
        "best_epoch": best_epoch, "val_auc": best_auc,
        "test_auc": {k: roc_auc(model.predict_proba(v.crops), v.labels.numpy()) for k, v in tests.items()},
        "history": history, "config": dataclasses.asdict(config),
        "minutes": round((time.perf_counter() - t0) / 60, 2),
    }
    output = Path(config.output)
    save_grasp_outcome(model, output, extra={"training": {k: metrics[k] for k in
                                                           ("trials", "views", "best_epoch", "val_auc",
                                                                          "test_auc")}})
    (output.parent / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    return metrics
