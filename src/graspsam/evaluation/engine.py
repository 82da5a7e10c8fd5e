"""The evaluation engine behind ``graspsam eval``: success rates on Base, New and H, as in the paper.

For every (image, object) sample of the Base and the New test splits, a prompt is drawn from the
ground-truth mask (seeded by ``(seed, split, index)``, so a run is repeatable and independent of
order), the detector predicts ranked grasps (and the object's mask), and
:class:`graspsam.evaluation.metric.GraspSuccessMetric` scores them: IoU > 0.25 within 30° of any
ground-truth rectangle of that object; a predicted mask of another object is a failure.

Rates are reported as fractions in [0, 1], the way the paper's tables print them; ``H`` is the
harmonic mean of Base and New. ``text`` prompts use the sample's object name / instruction through
the language path (Grounding DINO -> the best box), as for Grasp-Anything++ in the paper.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from graspsam.data.prompts import PromptSampler
from graspsam.evaluation.metric import GraspSuccessMetric, SampleResult
from graspsam.inference.detector import GraspDetector, GraspPrediction, GroundTruth
from graspsam.inference.language import GroundingDINO
from graspsam.structures.grasps import Grasps
from graspsam.structures.prompts import Prompt, PromptError, clicks_of

EVAL_PROMPTS = ("1point", "3points", "5points", "10points", "box", "text")
PROMPT_TITLES = {
    "1point": "1 point",
    "3points": "3 points",
    "5points": "5 points",
    "10points": "10 points",
    "box": "Box",
    "text": "Text",
}
SPLITS = ("base", "new")
# The prompt kinds drawn at random from the mask (the clicks); a box (the mask's tight box) and a text
# prompt are the same under every seed.
SEEDED_PROMPTS = tuple(p for p in EVAL_PROMPTS if clicks_of(p))  # type: ignore[arg-type]


@dataclass
class EvalResult:
    """One (detector, dataset, prompt) cell: fractions per split and top-k."""

    model: str
    dataset: str
    prompt: str
    seed: int
    top_k: tuple[int, ...]
    rates: dict[str, dict[int, float]]  # split -> k -> fraction
    samples: dict[str, int]
    details: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def base(self) -> float | None:
        return self.rates.get("base", {}).get(self.top_k[0])

    @property
    def new(self) -> float | None:
        return self.rates.get("new", {}).get(self.top_k[0])

    def h(self, k: int | None = None) -> float | None:
        k = self.top_k[0] if k is None else k
        b, n = self.rates.get("base", {}).get(k), self.rates.get("new", {}).get(k)
        if b is None or n is None:
            return None
        return 0.0 if b + n <= 0 else 2 * b * n / (b + n)

    def to_dict(self) -> dict[str, Any]:
        total = sum(self.samples.values())
        out: dict[str, Any] = {
            "model": self.model,
            "dataset": self.dataset,
            "prompt": self.prompt,
            "seed": self.seed,
            "base": self.base,
            "new": self.new,
            "h": self.h(),
            "samples": self.samples,
            # Every split's rates (``--splits all`` or ``val`` has no Base / New / H).
            "rates": {split: {str(k): v for k, v in by_k.items()} for split, by_k in self.rates.items()},
            "top_k": {
                str(k): {
                    "base": self.rates.get("base", {}).get(k),
                    "new": self.rates.get("new", {}).get(k),
                    "h": self.h(k),
                }
                for k in self.top_k
            },
            "seconds": self.seconds,
            "samples_per_s": total / self.seconds if self.seconds > 0 else None,
        }
        out.update(self.details)
        return out


class TextPrompts:
    """Turns the sample's text into a box prompt through a grounding model (loaded on first use)."""

    def __init__(self, grounder: Callable[[np.ndarray, str], Any] | None = None) -> None:
        self._grounder = grounder

    def __call__(self, image: np.ndarray, text: str | None, index: int) -> Prompt | None:
        if not text:
            raise PromptError(f"sample {index} has no text (object name / instruction) for a text prompt")
        if self._grounder is None:
            # GroundingDINO names the missing [language] extra itself when transformers is absent.
            self._grounder = GroundingDINO()
        found = self._grounder(image, text)
        if len(found) == 0:
            return None  # nothing grounded: a failure, never skipped
        return Prompt(box=np.asarray(found.boxes[0], np.float32), meta={"text": text})


def make_prompt(
    sample: dict[str, Any],
    prompt: str,
    seed: int,
    split: str,
    index: int,
    text_prompts: TextPrompts | None = None,
) -> Prompt | None:
    """The prompt for one sample; ``None`` when a text prompt grounds to nothing (a failure)."""
    if prompt == "text":
        return (text_prompts or TextPrompts())(sample["image"], sample.get("text"), index)
    if prompt not in EVAL_PROMPTS:
        raise ValueError(f"unknown prompt {prompt!r}; choose from {', '.join(EVAL_PROMPTS)}")

    # One stream per split: the Base and New sets never share prompt draws.
    split_id = SPLITS.index(split) if split in SPLITS else 2
    return PromptSampler(prompt, seed=seed * 7 + split_id)(sample["mask"], index)


def evaluate(
    detector: GraspDetector,
    splits: dict[str, Sequence[dict[str, Any]]],
    *,
    prompt: str = "10points",
    seed: int = 0,
    top_k: Sequence[int] = (1,),
    dataset_name: str = "",
    max_samples: int | None = None,
    progress: bool = False,
    text_prompts: TextPrompts | None = None,
    metric_kwargs: dict[str, Any] | None = None,
    pictures: str | Path | None = None,
) -> EvalResult:
    """Score ``detector`` on each split (``{"base": dataset, "new": dataset}``), one prompt type.

    ``pictures``: a folder for one picture per scored sample (:mod:`graspsam.evaluation.pictures`).
    """
    if prompt not in EVAL_PROMPTS:
        raise ValueError(f"unknown prompt {prompt!r}; choose from {', '.join(EVAL_PROMPTS)}")
    top_k = tuple(sorted({int(k) for k in top_k}))
    if prompt == "text" and text_prompts is None:
        text_prompts = TextPrompts()  # one grounding model for the whole run, loaded on first use
    metric = GraspSuccessMetric(top_k=top_k, **(metric_kwargs or {}))
    samples: dict[str, int] = {}
    # Each scored sample's outcome, by its index in the split: what a paired comparison of two models
    # on the same samples needs (graspsam.evaluation.paired).
    per_sample: dict[str, dict[str, Any]] = {}
    skipped = {"no_ground_truth": 0, "empty_mask": 0}
    no_text_box = 0
    t0 = time.perf_counter()
    for split, data in splits.items():
        n = len(data) if max_samples is None else min(len(data), max_samples)
        indices: Iterable[int] = range(n)
        if progress:
            try:  # tqdm comes with the [train] / [sim] extras; without it, no bar
                from tqdm import tqdm
            except ImportError:
                tqdm = None
            if tqdm is not None:
                indices = tqdm(indices, desc=f"{dataset_name or 'eval'} {split} {prompt}", leave=False)
        count = 0
        rows: dict[str, Any] = {"index": [], "success": {str(k): [] for k in top_k}, "mask_iou": [],
                                "wrong_object": []}
        per_sample[split] = rows
        for i in indices:
            sample = data[i]
            gt_grasps = sample["grasps"]
            mask = np.asarray(sample["mask"], bool)
            if len(gt_grasps) == 0:
                skipped["no_ground_truth"] += 1
                continue
            if not mask.any():
                skipped["empty_mask"] += 1
                continue
            p = make_prompt(sample, prompt, seed, split, i, text_prompts)
            count += 1
            if p is None:
                no_text_box += 1
                res = metric.update(Grasps.empty(), gt_grasps, split)
                _record(rows, i, res)
                if pictures is not None:
                    _picture(pictures, split, i, res, sample, None, GraspPrediction(Grasps.empty()),
                             top_k, f"{dataset_name} {split} #{i} {PROMPT_TITLES[prompt]}: not grounded")
                continue
            pred = detector.predict(
                sample["image"],
                [p],
                depth=sample.get("depth"),
                intrinsics=sample.get("intrinsics"),
                ground_truth=[GroundTruth(mask, gt_grasps)],
                top_k=max(top_k),
            )[0]
            res = metric.update(pred.grasps, gt_grasps, split, pred_mask=pred.mask, gt_mask=mask)
            _record(rows, i, res)
            if pictures is not None:
                iou = "" if res.mask_iou is None else f", mask IoU {res.mask_iou:.2f}"
                _picture(pictures, split, i, res, sample, p, pred, top_k,
                         f"{dataset_name} {split} #{i} {PROMPT_TITLES[prompt]}{iou}")
        samples[split] = count
    seconds = time.perf_counter() - t0
    computed = metric.compute()
    rates = {s: {k: computed[s][f"success_rate@{k}"] / 100.0 for k in top_k} for s in splits if s in computed}
    details = {
        "skipped": skipped,
        "text_not_grounded": no_text_box,
        "wrong_object": {s: computed[s]["wrong_object"] for s in rates},
        "mean_mask_iou": {s: computed[s]["mean_mask_iou"] for s in rates},
        "no_prediction": {s: computed[s]["no_prediction"] for s in rates},
        "metric": computed["settings"],
        "per_sample": {s: per_sample[s] for s in rates},
    }
    return EvalResult(
        getattr(detector, "name", type(detector).__name__),
        dataset_name,
        prompt,
        seed,
        top_k,
        rates,
        samples,
        details,
        seconds,
    )


def _picture(folder: str | Path, split: str, index: int, res: SampleResult, sample: dict[str, Any],
             prompt: Prompt | None, pred: GraspPrediction, top_k: Sequence[int], title: str) -> None:
    from graspsam.evaluation.pictures import sample_picture, save_sample_picture

    picture = sample_picture(sample["image"], prompt, pred, sample["grasps"], top_k=max(top_k), title=title)
    save_sample_picture(folder, split, index, res.success[top_k[0]], picture)


def _record(rows: dict[str, Any], index: int, res: SampleResult) -> None:
    rows["index"].append(int(index))
    for k, ok in res.success.items():
        rows["success"][str(k)].append(bool(ok))
    rows["mask_iou"].append(None if res.mask_iou is None else round(float(res.mask_iou), 4))
    rows["wrong_object"].append(bool(res.wrong_object))


def mean_over_seeds(results: Sequence[EvalResult]) -> EvalResult:
    """One cell's results under several prompt seeds (the same detector, data, prompt kind and top-k)
    as one result whose rates are the means over the seeds.

    One seed's clicks are one draw of where a user might click; on a few dozen samples the rate moves
    by several points from draw to draw. The mean over draws estimates the detector's rate for that
    prompt kind; ``details["rates_by_seed"]`` keeps each draw's rate and ``details["seeds"]`` the seeds.
    The per-sample outcomes stay with the per-seed results (a paired comparison keys them by seed).
    """
    if not results:
        raise ValueError("mean_over_seeds needs at least one result")
    first = results[0]
    seeds = [r.seed for r in results]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"each seed once, got seeds {seeds}")
    for r in results[1:]:
        same = (r.model, r.dataset, r.prompt, r.top_k, r.samples)
        if same != (first.model, first.dataset, first.prompt, first.top_k, first.samples):
            raise ValueError(
                "mean_over_seeds averages one cell over seeds; got different cells: "
                f"{(first.model, first.dataset, first.prompt, first.top_k, first.samples)} and {same}"
            )
    by_seed = {split: {k: [r.rates[split][k] for r in results] for k in first.top_k} for split in first.rates}
    rates = {split: {k: float(np.mean(v)) for k, v in by_k.items()} for split, by_k in by_seed.items()}
    details = {
        "seeds": seeds,
        "rates_by_seed": {split: {str(k): v for k, v in by_k.items()} for split, by_k in by_seed.items()},
    }
    return EvalResult(first.model, first.dataset, first.prompt, first.seed, first.top_k, rates,
                      dict(first.samples), details, float(sum(r.seconds for r in results)))


def _fmt(x: float | None) -> str:
    return "  -  " if x is None else f"{x:.2f}"


def format_table(results: list[EvalResult], k: int | None = None) -> str:
    """The paper's layout: one row per model (and prompt), Base / New / H under each dataset.

    Results on other splits (``--splits all``, or user split lists) get a column per split instead,
    with H only when both Base and New are among them.
    """
    datasets = list(dict.fromkeys(r.dataset for r in results))
    rows = list(dict.fromkeys((r.model, r.prompt) for r in results))
    by = {(r.model, r.prompt, r.dataset): r for r in results}
    splits = list(dict.fromkeys(s for r in results for s in r.rates))
    if set(splits) <= {"base", "new"}:
        columns = ["base", "new", "h"]
    else:
        columns = splits + (["h"] if {"base", "new"} <= set(splits) else [])
    paper = columns == ["base", "new", "h"]
    titles = [{"base": "Base", "new": "New", "h": "H"}.get(c, c) for c in columns]
    multi_prompt = len({p for _, p in rows}) > 1
    names = [f"{m} ({PROMPT_TITLES.get(p, p)})" if multi_prompt else m for m, p in rows]
    w0 = max([len("Methods"), *map(len, names)]) + 2
    width = 0 if paper else max(5, *map(len, titles))
    cell = max(20, len(columns) * (width + 1) + 3)
    line1 = "Methods".ljust(w0) + "".join(f"| {d[: cell - 2]:^{cell - 2}} " for d in datasets)
    heading = "Base  New   H   " if paper else " ".join(t.center(width) for t in titles)
    line2 = "".ljust(w0) + "".join("| " + heading.center(cell - 2) + " " for _ in datasets)
    sep = "-" * len(line1)
    out = [sep, line1, line2, sep]
    for (m, p), name in zip(rows, names):
        s = name.ljust(w0)
        for d in datasets:
            r = by.get((m, p, d))
            if r is None:
                s += "| " + "".center(cell - 2) + " "
                continue
            kk = r.top_k[0] if k is None else k
            vals = [r.h(kk) if c == "h" else r.rates.get(c, {}).get(kk) for c in columns]
            s += "| " + " ".join(_fmt(v).center(width) for v in vals).center(cell - 2) + " "
        out.append(s)
    out.append(sep)
    return "\n".join(out)
