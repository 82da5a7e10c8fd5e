"""Paired comparison: per-sample outcomes from the engine, exact McNemar, pairing rules, the CLI."""

from __future__ import annotations

import json
from math import comb

import pytest

from graspsam.apps.cli import main
from graspsam.evaluation.engine import evaluate
from graspsam.evaluation.paired import compare_outcomes, compare_reports, mcnemar_exact, outcomes
from graspsam.inference.detector_registry import build_detector
from test_eval_engine import SPLITS, Shifted


class EveryOther:
    """The oracle on even calls, its grasps moved off the object on odd ones."""

    name = "every_other"

    def __init__(self) -> None:
        self.good, self.bad, self.calls = build_detector("oracle"), Shifted(40.0), 0

    def predict(self, image, prompts, **kw):
        self.calls += 1
        return (self.good if self.calls % 2 else self.bad).predict(image, prompts, **kw)


def test_mcnemar_exact_values():
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(0, 5) == pytest.approx(2 / 32)
    assert mcnemar_exact(1, 9) == pytest.approx(2 * (1 + 10) / 1024)  # 0.021484375
    assert mcnemar_exact(9, 1) == mcnemar_exact(1, 9)
    assert mcnemar_exact(5, 5) == 1.0
    n, k = 46, 20
    assert mcnemar_exact(k, n - k) == pytest.approx(2 * sum(comb(n, i) for i in range(k + 1)) / 2**n)
    with pytest.raises(ValueError, match=">= 0"):
        mcnemar_exact(-1, 3)


def test_mcnemar_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    for a, b in [(3, 11), (20, 26), (6, 9), (0, 7)]:
        assert mcnemar_exact(a, b) == pytest.approx(stats.binomtest(a, a + b, 0.5).pvalue)


def test_engine_records_each_sample_and_pairs_them():
    good = evaluate(build_detector("oracle"), SPLITS, dataset_name="toy").to_dict()
    flaky = evaluate(EveryOther(), SPLITS, dataset_name="toy").to_dict()
    json.dumps(flaky, allow_nan=False)
    assert good["per_sample"]["base"]["index"] == list(range(6))
    assert good["per_sample"]["new"]["success"]["1"] == [True] * 4
    # Calls alternate across both splits: 6 Base samples then 4 New ones.
    assert flaky["per_sample"]["base"]["success"]["1"] == [True, False] * 3
    assert flaky["per_sample"]["new"]["success"]["1"] == [True, False] * 2
    assert sum(flaky["per_sample"]["base"]["success"]["1"]) / 6 == pytest.approx(flaky["base"])
    c = compare_reports([good], [flaky], by="split")
    assert (c["all"].both, c["all"].only_a, c["all"].only_b, c["all"].neither) == (5, 5, 0, 0)
    assert c["all"].p_value == pytest.approx(2 / 32)
    assert c["toy 10points base"].only_a == 3 and c["toy 10points new"].only_a == 2


def test_other_prompts_or_seeds_are_other_items():
    a = evaluate(build_detector("oracle"), SPLITS, dataset_name="toy", seed=0).to_dict()
    b = evaluate(build_detector("oracle"), SPLITS, dataset_name="toy", seed=1).to_dict()
    with pytest.raises(ValueError, match="different items: 10 only in A"):
        compare_reports([a], [b])
    stale = {k: v for k, v in a.items() if k != "per_sample"}
    with pytest.raises(ValueError, match="no per-sample outcomes"):
        outcomes({"results": [stale]})


def _sim_report(seed: int, successes: list[bool]) -> dict:
    return {"config": {"seed": seed}, "successes": sum(successes),
            "attempt_log": [{"scene": i, "target": f"obj{i % 3}", "success": ok}
                            for i, ok in enumerate(successes)]}


def test_sim_eval_reports_pool_over_seeds():
    a = [_sim_report(0, [True, True, False, True]), _sim_report(1, [False, True, True, True])]
    b = [_sim_report(0, [True, False, False, True]), _sim_report(1, [True, True, True, False])]
    c = compare_reports(a, b, by="split")
    assert (c["all"].a_successes, c["all"].b_successes, c["all"].items) == (6, 5, 8)
    assert (c["all"].only_a, c["all"].only_b) == (2, 1)
    assert (c["seed 0"].only_a, c["seed 0"].only_b) == (1, 0)
    with pytest.raises(ValueError, match="appear in two reports"):
        compare_reports([a[0], a[0]], b)
    with pytest.raises(ValueError, match="different items"):
        compare_reports(a[:1], b)
    with pytest.raises(ValueError, match="malformed report: KeyError 'success'"):
        outcomes({"config": {"seed": 0}, "attempt_log": [{"scene": 0, "target": "t"}]})


def test_compare_outcomes_rejects_empty_and_mismatched():
    with pytest.raises(ValueError, match="no items"):
        compare_outcomes({}, {})
    with pytest.raises(ValueError, match="1 only in B"):
        compare_outcomes({1: True}, {1: False, 2: True})


def test_compare_cli(tmp_path, capsys):
    good = evaluate(build_detector("oracle"), SPLITS, dataset_name="toy")
    flaky = evaluate(EveryOther(), SPLITS, dataset_name="toy")
    for name, r in (("a.json", good), ("b.json", flaky)):
        (tmp_path / name).write_text(json.dumps({"results": [r.to_dict()]}))
    out = tmp_path / "cmp.json"
    assert main(["compare", str(tmp_path / "a.json"), str(tmp_path / "b.json"), "--by", "split",
                 "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "A 10 / B 5 of 10; only A 5, only B 0; exact McNemar p = 0.062" in text
    saved = json.loads(out.read_text())
    assert saved["comparisons"]["toy 10points new"]["only_a"] == 2
    assert main(["compare", str(tmp_path / "a.json"), str(tmp_path / "missing.json")]) == 2
    (tmp_path / "bad.json").write_text("{not json")
    assert main(["compare", str(tmp_path / "bad.json"), str(tmp_path / "b.json")]) == 2
    (tmp_path / "sim.json").write_text(json.dumps(_sim_report(0, [True])))
    assert main(["compare", str(tmp_path / "a.json"), str(tmp_path / "sim.json")]) == 2
    err = capsys.readouterr().err
    assert "no such report file" in err and "not a JSON report" in err and "different items" in err


def _seeded_report(model: str, passes: dict[int, list[bool]], prompt: str = "1point") -> dict:
    """A ``graspsam eval --seed`` report: per seed, which of the samples ``0..n-1`` passed."""
    cells = []
    for seed, ok in passes.items():
        cells.append({"model": model, "dataset": "toy", "prompt": prompt, "seed": seed, "rates": {},
                      "metric": {"top_k": [1]},
                      "per_sample": {"all": {"index": list(range(len(ok))), "success": {"1": ok}}}})
    return {"results": cells}


def test_draws_of_one_sample_are_one_unit():
    # Sample 0 passes under A and fails under B in every one of ten draws; the rest pass under both.
    a = _seeded_report("a", {s: [True] * 8 for s in range(10)})
    b = _seeded_report("b", {s: [False] + [True] * 7 for s in range(10)})
    c = compare_reports([a], [b])["all"]
    assert (c.only_a, c.only_b, c.items) == (10, 0, 80)
    assert (c.units, c.units_a, c.units_b) == (8, 1, 0)
    # One photograph is no evidence, however many draws it was clicked in (items alone: p = 0.002).
    assert c.p_value == 1.0
    assert "of 8 samples, A ahead on 1, B on 0; exact sign test over samples p = 1.000" in str(c)
    # Six photographs that favour A in every draw: the sign test over six units.
    b6 = _seeded_report("b", {s: [False] * 6 + [True] * 2 for s in range(10)})
    c6 = compare_reports([a], [b6])["all"]
    assert (c6.only_a, c6.units_a, c6.units_b) == (60, 6, 0)
    assert c6.p_value == pytest.approx(2 / 64)


def test_a_unit_split_between_draws_counts_for_the_side_with_more_passes():
    # Sample 0: A passes draws 0-2, B passes draws 3-4 (A ahead 3 to 2); sample 1: B ahead; sample 2
    # level (A in draw 0, B in draw 1): a tie, which favours neither.
    a = _seeded_report("a", {0: [True, False, True], 1: [True, False, False], 2: [True, False, False],
                             3: [False, False, False], 4: [False, True, False]})
    b = _seeded_report("b", {0: [False, True, False], 1: [False, True, True], 2: [False, True, False],
                             3: [True, True, False], 4: [True, True, False]})
    c = compare_reports([a], [b])["all"]
    assert (c.units, c.units_a, c.units_b) == (3, 1, 1)
    assert c.p_value == 1.0
    assert c.to_dict()["test"] == "exact sign test over samples"


def test_prompts_of_one_sample_pool_into_one_unit():
    a = [_seeded_report("a", {0: [True, True]}, p)["results"][0] for p in ("1point", "10points", "box")]
    b = [_seeded_report("b", {0: [False, True]}, p)["results"][0] for p in ("1point", "10points", "box")]
    c = compare_reports([{"results": a}], [{"results": b}], by="dataset")
    assert (c["all"].only_a, c["all"].units, c["all"].units_a) == (3, 2, 1)
    # Within one prompt and one draw a unit is one item: McNemar, as for a single-draw report.
    per_prompt = c["toy box"]
    assert (per_prompt.units, per_prompt.items, per_prompt.test) == (2, 2, "exact McNemar")
    assert per_prompt.p_value == mcnemar_exact(1, 0)


def test_sim_attempts_are_their_own_units():
    a = [_sim_report(0, [True, True, False, True])]
    b = [_sim_report(0, [True, False, False, False])]
    c = compare_reports(a, b)["all"]
    assert (c.units, c.units_a, c.units_b) == (4, 2, 0) and c.test == "exact McNemar"
    assert c.p_value == mcnemar_exact(2, 0)
