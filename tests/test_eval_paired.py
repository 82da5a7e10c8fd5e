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
