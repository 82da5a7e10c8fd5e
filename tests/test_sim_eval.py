"""sim-eval: the robot protocol with the oracle and stand-in detectors; determinism; the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("pybullet")

from graspsam.inference.detector import GraspPrediction
from graspsam.inference.detector_registry import build_detector
from graspsam.sim.evaluate import (
    FAILURE_MODES,
    SimEvalConfig,
    build_scenario,
    failure_mode,
    make_prompt,
    object_set_for_eval,
    pool_reports,
    sim_eval,
    wilson_interval,
)
from graspsam.structures.grasps import Grasps

pytestmark = pytest.mark.sim

TINY = dict(scenes=2, objects_per_scene=2, image_size=128, gt_candidates=8, gt_positives=1)


class CornerDetector:
    """Always grasps the table in the image corner: every attempt must fail."""

    name = "corner"

    def predict(self, image, prompts, *, depth=None, intrinsics=None, ground_truth=None, top_k=1):
        assert ground_truth is None  # a real detector never sees the ground truth
        return [GraspPrediction(Grasps(np.array([[6.0, 6.0]]), 0.0, 30.0, 8.0, 1.0)) for _ in prompts]


def _strip(report):
    """The report without wall-clock timings and picture names (the only parts allowed to differ)."""
    out = {k: v for k, v in report.items() if k != "timing"}
    out["attempt_log"] = [{k: v for k, v in r.items() if k != "picture"} for r in report["attempt_log"]]
    return out


def test_oracle_is_deterministic_and_succeeds(tmp_path):
    config = SimEvalConfig(seed=3, **TINY)
    oracle = build_detector("oracle")
    a = sim_eval(oracle, config, pictures=tmp_path / "pics")
    b = sim_eval(build_detector("oracle"), config)
    assert json.dumps(_strip(a), sort_keys=True) == json.dumps(_strip(b), sort_keys=True)
    assert a["attempts"] == 2 and a["successes"] >= 1  # verified grasps re-executed
    assert a["success_rate"] == a["successes"] / a["attempts"]
    for r in a["attempt_log"]:  # a success was gripped when the fingers closed
        assert (r["failure"] is None) == r["success"]
        assert r["trial"]["gripped_target"] or not r["success"]
    assert sum(a["failure_modes"].values()) == a["attempts"] - a["successes"]
    assert a["base"]["attempts"] + a["new"]["attempts"] == 2
    assert sum(v["attempts"] for v in a["per_object"].values()) == 2
    pictures = sorted(p.name for p in (tmp_path / "pics").glob("*.png"))
    assert len(pictures) == 2 and [r["picture"] for r in a["attempt_log"]] == pictures
    c = sim_eval(build_detector("oracle"), SimEvalConfig(seed=4, **TINY))
    assert [r["target"] for r in c["attempt_log"]] != [r["target"] for r in a["attempt_log"]] or \
        c["attempt_log"][0]["prompt"] != a["attempt_log"][0]["prompt"]


def test_scenarios_are_the_ones_sim_eval_runs():
    from graspsam.sim.world import World

    config = SimEvalConfig(seed=5, **TINY)
    objects = object_set_for_eval(config)
    log = sim_eval(CornerDetector(), config)["attempt_log"]
    with World() as world:
        first = [build_scenario(world, config, objects, i) for i in range(2)]
        again = build_scenario(world, config, objects, 1)
    for s, r in zip(first, log):
        assert s.target_spec.name == r["target"] == s.scene.objects[s.target].name
        assert [o.name for o in s.scene.objects] == r["objects"]
        assert s.prompt.to_dict() == r["prompt"]
        # the clicks fall on the target's true mask
        cols, rows = np.floor(s.prompt.point_coords).astype(int).T
        assert s.scene.mask(s.target)[rows, cols].all()
    assert again.prompt.to_dict() == first[1].prompt.to_dict()
    assert np.array_equal(again.scene.rgb, first[1].scene.rgb)


def test_a_target_buried_by_every_drop_is_dropped_last_onto_the_pile():
    """Seed 10's scenario 28: the small ru350 ended up hidden in all 8 ordinary drops (sim-eval used
    to stop there with an error); dropped last it lands on top, in view."""
    from graspsam.sim.world import World

    config = SimEvalConfig(seed=10, scenes=100, image_size=256)
    with World() as world:
        s = build_scenario(world, config, object_set_for_eval(config), 28)
    assert s.target_spec.name == "ru350" == s.scene.objects[s.target].name
    assert [o.name for o in s.scene.objects][-1] == "ru350" and s.scene.mask(s.target).sum() > 50


@pytest.mark.parametrize(("z", "falls"), [(float("nan"), True), (-59.3, True), (-0.02, True), (0.004, False)])
def test_a_lost_or_exploded_drop_counts_as_falling_through(monkeypatch, z, falls):
    """A fall through the table goes on for the whole settle, and Bullet's pose can end as NaN (seen
    on one machine in a full test run): only an object at rest on the table passes."""
    from dataclasses import replace

    from graspsam.sim import evaluate
    from graspsam.sim.evaluate import falls_through_table
    from graspsam.sim.objects import random_urdf

    class Dropped:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def add_object(self, spec, position, orientation):
            return 1

        def settle(self):
            pass

        def pose(self, body):
            return (np.array([0.0, 0.0, z]), np.array([0.0, 0.0, 0.0, 1.0]))

    monkeypatch.setattr(evaluate, "World", Dropped)
    spec = replace(random_urdf(167), name=f"probe{z}")  # its own cache entry
    assert falls_through_table(spec) is falls


def test_an_object_that_falls_through_the_table_is_never_drawn():
    """ru168 is too small for the table's collision: seed 3 used to draw it, and every one of its 5
    scenarios stopped sim-eval with an error. It is replaced; the other 19 draws stay as they were."""
    from graspsam.sim.evaluate import falls_through_table
    from graspsam.sim.objects import random_urdf, random_urdf_objects

    assert falls_through_table(random_urdf(168)) and not falls_through_table(random_urdf(167))
    config = SimEvalConfig(seed=3, scenes=100, image_size=256)
    names = [o.name for o in object_set_for_eval(config)]
    rng = np.random.default_rng([3, 11])  # the raw draws, as object_set_for_eval makes them
    base = random_urdf_objects("base")
    new = random_urdf_objects("new")
    raw = [base[i].name for i in sorted(rng.choice(len(base), 10, replace=False))]
    raw += [new[i].name for i in sorted(rng.choice(len(new), 5, replace=False))]
    assert "ru168" in raw and "ru168" not in names and len(set(names)) == 20
    assert names[:10] == raw[:10] and len(set(names[10:15]) - set(raw[10:15])) == 1


def test_a_bad_detector_fails_every_attempt():
    report = sim_eval(CornerDetector(), SimEvalConfig(seed=3, **TINY))
    assert report["success_rate"] == 0.0 and report["attempts"] == 2
    assert set(report["reasons"]) <= {"not_lifted", "wrong_object"}
    # The table corner holds nothing: the fingers close on air.
    assert report["failure_modes"] == {"missed": 2}
    assert not any(r["trial"]["gripped_target"] for r in report["attempt_log"])


class TrueMaskCornerDetector(CornerDetector):
    """The corner grasp, with the target's true mask (a stand-in for a perfect segmenter)."""

    name = "true-mask-corner"
    uses_ground_truth = True

    def __init__(self):
        self.seen = []

    def predict(self, image, prompts, *, depth=None, intrinsics=None, ground_truth=None, top_k=1):
        self.seen.append((None if intrinsics is None else np.asarray(intrinsics).copy(), top_k))
        preds = super().predict(image, prompts, depth=depth, top_k=top_k)
        return [GraspPrediction(p.grasps, mask=gt.mask) for p, gt in zip(preds, ground_truth)]


def test_sim_eval_gives_the_camera_and_a_reranker_moves_the_grasp_onto_the_object():
    from graspsam.inference.reranker import GraspReranker, RerankedDetector
    from graspsam.modeling.grasp_outcome import GraspOutcomeNet

    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    inner = TrueMaskCornerDetector()
    report = sim_eval(RerankedDetector(inner, GraspReranker(GraspOutcomeNet(), candidates=16)),
                      SimEvalConfig(seed=3, **TINY))
    assert report["predictor"] == "true-mask-corner+rerank"
    k, top_k = inner.seen[0]
    assert k is not None and k.shape == (3, 3) and k[0, 0] > 0 and top_k == 10
    # The corner grasp misses everything; the reranker executes a candidate over the target's mask.
    for r in report["attempt_log"]:
        assert r["grasp"]["center"] != [6.0, 6.0]
    assert report["failure_modes"].get("missed", 0) < 2


def test_failure_modes_follow_the_trial_contacts():
    def rec(reason, **trial):
        base = {"contact_stop": False, "gripped_target": False, "target_rise": 0.0}
        return {"success": reason == "lifted", "reason": reason, "trial": {**base, **trial}}

    assert failure_mode(rec("lifted", gripped_target=True)) is None
    assert failure_mode(rec("not_lifted", gripped_target=True)) == "slipped"
    assert failure_mode(rec("not_lifted", gripped_target=True, contact_stop=True)) == "slipped"
    assert failure_mode(rec("not_lifted", contact_stop=True)) == "approach_blocked"
    assert failure_mode(rec("not_lifted")) == "missed"
    assert failure_mode(rec("wrong_object", gripped_target=True)) == "wrong_object"
    assert failure_mode(rec("dropped")) == "dropped"
    assert failure_mode({"success": False, "reason": "invalid_grasp"}) == "invalid_grasp"
    assert failure_mode({"success": False, "reason": "no_grasp"}) in FAILURE_MODES


def test_object_set_and_prompts():
    config = SimEvalConfig()
    objects = object_set_for_eval(config)
    assert len(objects) == 20 and len({o.name for o in objects}) == 20
    assert sum(o.split == "base" for o in objects) == 10
    assert [o.name for o in objects] == [o.name for o in object_set_for_eval(SimEvalConfig())]
    with pytest.raises(ValueError, match="prompt"):
        SimEvalConfig(prompt="gaze")

    class FakeScene:
        def __init__(self):
            self.objects = [type("O", (), {"text": "red object"})()]

        def mask(self, i):
            m = np.zeros((20, 20), bool)
            m[5:10, 8:12] = True
            return m

    rng = np.random.default_rng(0)
    p10 = make_prompt(FakeScene(), 0, "10points", rng)
    assert p10.point_coords.shape == (10, 2) and (p10.point_labels == 1).all()
    assert ((p10.point_coords[:, 0] > 8) & (p10.point_coords[:, 0] < 12)).all()
    assert make_prompt(FakeScene(), 0, "box", rng).box.tolist() == [8, 5, 12, 10]
    assert make_prompt(FakeScene(), 0, "text", rng).text == "red object"


def test_cli_sim_eval_and_generate(tmp_path, capsys):
    from graspsam.apps.cli import main

    assert main(["sim", "eval", "--model", "oracle", "--scenes", "1", "--seed", "0", "--image-size", "128",
                 "--quiet", "--json", "-"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["attempts"] == 1 and out["success_rate"] in (0.0, 1.0) and out["predictor"] == "oracle"
    assert main(["sim", "eval", "--model", "no-such-detector", "--scenes", "1"]) == 2
    assert "unknown detector" in capsys.readouterr().err
    assert main(["sim", "generate", "--out", str(tmp_path / "d"), "--kind", "single", "--scenes", "1",
                 "--image-size", "96", "--candidates", "3", "--quiet", "--json", "-"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["scenes_done"] == 1 and (tmp_path / "d" / "splits" / "seen.txt").is_file()
    assert main(["sim", "generate", "--out", str(tmp_path / "e"), "--shard", "1/1"]) == 2
    assert main(["sim", "eval", "--model", "oracle", "--model-arg", "seed"]) == 2
    assert "KEY=VALUE" in capsys.readouterr().err
    assert main(["sim", "eval", "--model", "oracle", "--model-arg", "sede=1", "--scenes", "1"]) == 2
    assert "no option(s) sede" in capsys.readouterr().err


def test_model_args_are_parsed():
    from graspsam.apps.commands.sim import _model_kwargs

    assert _model_kwargs(["model=graspsam_tiny_rein", "seed=3", "half=true"]) == {
        "model": "graspsam_tiny_rein", "seed": 3, "half": True}


def test_a_model_arg_sets_the_decoding_threshold():
    from graspsam.apps.commands.sim import _model_kwargs

    kwargs = _model_kwargs(["model=graspsam_tiny_rein", 'postprocess={"threshold": 0.05}'])
    detector = build_detector("graspsam", **kwargs)
    assert detector.predictor.postprocess_config.threshold == 0.05
    with pytest.raises(ValueError, match="unknown post-processing setting"):
        build_detector("graspsam", model="graspsam_tiny_rein", postprocess={"treshold": 0.05})


def test_opening_margin_widens_every_executed_grasp():
    config = SimEvalConfig(seed=3, **TINY)
    plain = sim_eval(CornerDetector(), config)
    wide = sim_eval(CornerDetector(), SimEvalConfig(seed=3, opening_margin=0.02, **TINY))
    for a, b in zip(plain["attempt_log"], wide["attempt_log"]):
        assert b["world_grasp"]["opening"] == pytest.approx(a["world_grasp"]["opening"] + 0.02, abs=2e-6)
    assert wide["config"]["opening_margin"] == 0.02
    with pytest.raises(ValueError, match="opening_margin"):
        SimEvalConfig(opening_margin=-0.01)


class NudgedDetector:
    """A fixed grasp at the image centre, moved by ``eps`` (float noise such as another thread count)."""

    name = "nudged"

    def __init__(self, eps: float):
        self.eps = eps

    def predict(self, image, prompts, *, depth=None, intrinsics=None, ground_truth=None, top_k=1):
        h, w = image.shape[:2]
        g = Grasps(np.array([[w / 2 + self.eps, h / 2]]), 0.3 + self.eps, 20.0 + self.eps, 8.0, 1.0)
        return [GraspPrediction(g) for _ in prompts]


def test_executed_pose_is_on_the_pose_grid_so_float_noise_cannot_change_a_trial():
    from graspsam.sim.evaluate import POSE_GRID_M, POSE_GRID_RAD, on_pose_grid
    from graspsam.sim.gripper import WorldGrasp

    g = WorldGrasp(x=0.0123456, y=-0.0654321, surface_z=0.0311111, yaw=0.621072827, opening=0.0957371)
    snapped = on_pose_grid(g)
    assert on_pose_grid(WorldGrasp(**{k: v + 1e-9 for k, v in g.to_dict().items()})) == snapped
    for k, v in snapped.to_dict().items():
        step = POSE_GRID_RAD if k == "yaw" else POSE_GRID_M
        assert abs(v - getattr(g, k)) <= step / 2 + 1e-12
    config = SimEvalConfig(seed=3, **TINY)
    a, b = sim_eval(NudgedDetector(0.0), config), sim_eval(NudgedDetector(1e-7), config)
    for ra, rb in zip(a["attempt_log"], b["attempt_log"]):
        assert ra["grasp"]["angle"] != rb["grasp"]["angle"]  # the predictions differ ...
        assert ra["world_grasp"] == rb["world_grasp"]  # ... the executed poses do not
        assert (ra["success"], ra["trial"]) == (rb["success"], rb["trial"])
        for k, v in ra["world_grasp"].items():
            step = POSE_GRID_RAD if k == "yaw" else POSE_GRID_M
            assert abs(v / step - round(v / step)) < 1e-6, (k, v)


def test_wilson_interval():
    lo, hi = wilson_interval(63, 100)
    assert lo < 0.63 < hi and 0.52 < lo < 0.54 and 0.71 < hi < 0.72  # the textbook 95 % interval
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0
    assert wilson_interval(0, 10)[1] > 0  # no successes in 10 tries does not prove a rate of 0
    a, b = wilson_interval(126, 200), wilson_interval(63, 100)
    assert b[1] - b[0] > a[1] - a[0]  # more attempts, a narrower interval
    assert wilson_interval(0, 0) is None
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(11, 10)


def test_pool_reports_counts_every_attempt_once():
    a = sim_eval(CornerDetector(), SimEvalConfig(seed=3, **TINY))
    b = sim_eval(build_detector("oracle"), SimEvalConfig(seed=5, **TINY))
    pooled = pool_reports([a, b])
    assert pooled["attempts"] == a["attempts"] + b["attempts"]
    assert pooled["successes"] == a["successes"] + b["successes"]
    assert list(pooled["per_seed"]) == ["3", "5"]
    assert pooled["per_seed"]["5"]["successes"] == b["successes"]
    assert pooled["base"]["attempts"] + pooled["new"]["attempts"] == pooled["attempts"]
    assert sum(pooled["failure_modes"].values()) == pooled["attempts"] - pooled["successes"]
    assert pooled["interval_95"] == wilson_interval(pooled["successes"], pooled["attempts"])
    with pytest.raises(ValueError, match="at least one"):
        pool_reports([])
