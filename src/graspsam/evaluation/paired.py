"""Paired comparison of two models scored on the same items: test samples or sim eval attempts.

Two models evaluated on one test set are not two independent samples. Most items are passed, or
failed, by both; only the items where they disagree say which model is better. Comparing the two
success rates as if they were independent (overlapping Wilson intervals) wastes that pairing and
misses real differences. Comparing them by eye calls noise a gain. The exact McNemar test uses only
the discordant items: under "no difference" each of them is equally likely to favour either model,
so the count ``only_b`` is Binomial(only_a + only_b, 1/2).

The items are keyed so that only the same item is paired:

* grasp success (:func:`graspsam.evaluation.engine.evaluate`, whose results carry ``per_sample``):
  ``(dataset, prompt, seed, split, index)``. The prompt and its seed are part of the key because a
  sample prompted with other clicks is another item.
* ``graspsam sim eval`` reports: ``(scenario seed, scene, target)``. Several seeds' reports are pooled.

Items are not always independent. A report of ``graspsam eval --seed 0-9`` scores each sample under
ten draws of clicks, and a report of several prompts scores it under each prompt: one photograph
that favours model A does so in most of its draws, so counting its ten items as ten would make four
photographs look like forty (a p-value far too small). The test is therefore taken over the
independent *units*: a test sample ``(dataset, split, index)`` with all its prompts and draws, or a
sim eval attempt. A unit favours A where A passes more of its items than B; the exact sign test on
the units that favour one side is the McNemar test when every unit holds one item, so a report of
one prompt and one draw is tested exactly as before.

    >>> from graspsam.evaluation.paired import compare_reports
    >>> c = compare_reports([report_a], [report_b])  # doctest: +SKIP
    >>> c.only_a, c.only_b, c.p_value  # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass
from math import comb
from typing import Any

Outcomes = dict[Hashable, bool]


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value for ``only_a`` items that only A passed and ``only_b`` that only B
    passed: twice the smaller binomial tail at p = 1/2, capped at 1 (1.0 with no discordant items)."""
    if only_a < 0 or only_b < 0:
        raise ValueError(f"discordant counts must be >= 0, got {only_a} and {only_b}")
    n = only_a + only_b
    if n == 0:
        return 1.0
    tail = sum(comb(n, i) for i in range(min(only_a, only_b) + 1))
    return min(1.0, 2.0 * tail / 2**n)


@dataclass(frozen=True)
class PairedComparison:
    """Counts of two models' outcomes on the same items, and the exact test over independent units.

    ``only_a`` / ``only_b`` count items; ``units_a`` / ``units_b`` count the units (samples with all
    their prompts and draws, or sim attempts) on which A, or B, passed more items. ``p_value`` is the
    exact sign test on those units: McNemar's when every unit is one item (``units == items``).
    """

    both: int
    only_a: int
    only_b: int
    neither: int
    units: int
    units_a: int
    units_b: int

    @property
    def items(self) -> int:
        return self.both + self.only_a + self.only_b + self.neither

    @property
    def a_successes(self) -> int:
        return self.both + self.only_a

    @property
    def b_successes(self) -> int:
        return self.both + self.only_b

    @property
    def p_value(self) -> float:
        return mcnemar_exact(self.units_a, self.units_b)

    @property
    def test(self) -> str:
        return "exact McNemar" if self.units == self.items else "exact sign test over samples"

    def to_dict(self) -> dict[str, Any]:
        return {"items": self.items, "a_successes": self.a_successes, "b_successes": self.b_successes,
                "both": self.both, "only_a": self.only_a, "only_b": self.only_b, "neither": self.neither,
                "units": self.units, "units_a": self.units_a, "units_b": self.units_b,
                "test": self.test, "p_value": self.p_value}

    def __str__(self) -> str:
        text = (f"A {self.a_successes} / B {self.b_successes} of {self.items}; only A {self.only_a}, "
                f"only B {self.only_b}; ")
        if self.units != self.items:
            text += f"of {self.units} samples, A ahead on {self.units_a}, B on {self.units_b}; "
        return text + f"{self.test} p = {self.p_value:.3f}"


def compare_outcomes(a: Mapping[Hashable, bool], b: Mapping[Hashable, bool]) -> PairedComparison:
    """Pair two models' outcomes item by item. Both must cover exactly the same items: an item that one
    model was scored on and the other was not would silently bias the comparison, so it is an error."""
    only_in_a = [k for k in a if k not in b]
    only_in_b = [k for k in b if k not in a]
    if only_in_a or only_in_b:
        raise ValueError(
            f"the two results cover different items: {len(only_in_a)} only in A (e.g. {only_in_a[:3]}), "
            f"{len(only_in_b)} only in B (e.g. {only_in_b[:3]}); compare runs on the same data, prompts, "
            "seeds and scenarios"
        )
    if not a:
        raise ValueError("nothing to compare: the results hold no items")
    counts = {(True, True): 0, (True, False): 0, (False, True): 0, (False, False): 0}
    lead: dict[Hashable, int] = {}  # per unit: A's passes minus B's
    for key, ok in a.items():
        pair = (bool(ok), bool(b[key]))
        counts[pair] += 1
        unit = unit_of(key)
        lead[unit] = lead.get(unit, 0) + int(pair[0]) - int(pair[1])
    return PairedComparison(counts[(True, True)], counts[(True, False)], counts[(False, True)],
                            counts[(False, False)], units=len(lead),
                            units_a=sum(d > 0 for d in lead.values()),
                            units_b=sum(d < 0 for d in lead.values()))


def unit_of(key: Hashable) -> Hashable:
    """The independent unit an item belongs to: a grasp-success item ``(dataset, prompt, seed, split,
    index)`` is one draw of one prompt on the sample ``(dataset, split, index)``; any other key (a sim
    eval attempt) is its own unit."""
    if isinstance(key, tuple) and len(key) == 5:
        dataset, _, _, split, index = key
        return (dataset, split, index)
    return key


def _eval_cells(report: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    """The grasp-success results in a report: an ``EvalResult.to_dict()``, ``graspsam eval --json``'s
    ``results``, or a mapping of names to such results (``scripts/default_model.py``'s files)."""
    if "per_sample" in report:
        return [report]
    if isinstance(report.get("results"), list):
        cells = [r for r in report["results"] if isinstance(r, Mapping)]
    else:
        cells = [v for v in report.values() if isinstance(v, Mapping) and "dataset" in v and "rates" in v]
    missing = [c.get("dataset", "?") for c in cells if "per_sample" not in c]
    if missing:
        raise ValueError(f"results for {missing} have no per-sample outcomes ('per_sample'); re-run the "
                         "evaluation with this version of graspsam")
    return cells


def outcomes(report: Mapping[str, Any]) -> Outcomes:
    """Item -> success of one model's report (a sim eval report or grasp-success results; see the module
    docstring for the keys). Grasp success is taken at each result's headline k (its first top-k)."""
    try:
        return _outcomes(report)
    except (KeyError, TypeError, IndexError) as exc:
        # A truncated or hand-edited report: name what is missing rather than fail deep inside.
        raise ValueError(f"malformed report: {type(exc).__name__} {exc}") from None


def _outcomes(report: Mapping[str, Any]) -> Outcomes:
    if "attempt_log" in report:
        seed = report.get("config", {}).get("seed")
        out: Outcomes = {}
        for a in report["attempt_log"]:
            key = (seed, a["scene"], a["target"])
            if key in out:
                raise ValueError(f"sim eval report lists attempt {key} twice")
            out[key] = bool(a["success"])
        return out
    cells = _eval_cells(report)
    if not cells:
        raise ValueError("not a sim eval report (no 'attempt_log') nor grasp-success results "
                         "(no 'per_sample')")
    models = {c.get("model") for c in cells}
    if len(models) > 1:
        raise ValueError(f"the report holds several models {sorted(map(str, models))}; pass one model's "
                         "results per side")
    out = {}
    for c in cells:
        k = str(c["metric"]["top_k"][0]) if "metric" in c else next(iter(c["top_k"]))
        for split, rows in c["per_sample"].items():
            for index, ok in zip(rows["index"], rows["success"][k], strict=True):
                out[(c["dataset"], c["prompt"], c["seed"], split, int(index))] = bool(ok)
    return out


def compare_reports(a: Sequence[Mapping[str, Any]], b: Sequence[Mapping[str, Any]],
                    by: str | None = None) -> dict[str, PairedComparison]:
    """Pool each side's reports (e.g. one sim eval report per scenario seed) and pair them.

    Returns ``{"all": comparison}``, plus one comparison per group when ``by`` is ``"dataset"`` (grasp
    success per dataset and prompt) or ``"split"`` (per dataset, prompt and Base / New split). Sim-eval
    reports are grouped per scenario seed either way."""
    if by not in (None, "dataset", "split"):
        raise ValueError(f"by must be None, 'dataset' or 'split', got {by!r}")
    pooled = []
    for side, reports in (("A", a), ("B", b)):
        if not reports:
            raise ValueError(f"side {side} has no reports")
        merged: Outcomes = {}
        for r in reports:
            part = outcomes(r)
            twice = merged.keys() & part.keys()
            if twice:
                raise ValueError(f"side {side}: {len(twice)} items appear in two reports "
                                 f"(e.g. {sorted(map(str, twice))[:3]})")
            merged.update(part)
        pooled.append(merged)
    out = {"all": compare_outcomes(*pooled)}
    if by is not None:
        for name in sorted({_group(k, by) for k in pooled[0]}):
            sel = [{k: v for k, v in side.items() if _group(k, by) == name} for side in pooled]
            out[name] = compare_outcomes(*sel)
    return out


def _group(key: Hashable, by: str) -> str:
    if not isinstance(key, tuple):
        return str(key)
    if len(key) == 3:  # sim eval (seed, scene, target)
        return f"seed {key[0]}"
    dataset, prompt, _, split, _ = key
    return f"{dataset} {prompt}" if by == "dataset" else f"{dataset} {prompt} {split}"
