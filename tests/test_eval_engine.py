"""Evaluation engine: the oracle scores 1.0, a shifted oracle 0, wrong masks fail, runs repeat."""

from __future__ import annotations

import json

import numpy as np
import pytest

from graspsam.evaluation.engine import evaluate, format_table, make_prompt
from graspsam.inference.detector import GraspPrediction, GroundTruth
from graspsam.inference.detector_registry import build_detector
from graspsam.structures.grasps import Grasps


def _samples(n: int, split: str, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        img = rng.integers(0, 255, (96, 96, 3), dtype=np.uint8)
        x, y = rng.integers(30, 66, 2)
        mask = np.zeros((96, 96), bool)
        mask[y - 12 : y + 12, x - 12 : x + 12] = True
        grasps = Grasps(np.array([[x, y], [x + 2, y]]), rng.uniform(-1.5, 1.5, 2), 30.0, 10.0, 1.0)
        out.append(
            {
                "image": img,
                "mask": mask,
                "grasps": grasps,
                "depth": None,
                "split": split,
                "text": "block",
                "key": f"{split}_{len(out)}",
            }
        )
    return out


SPLITS = {"base": _samples(6, "base", 0), "new": _samples(4, "new", 1)}


class Shifted:
    """The oracle's grasps moved far off the object: must score 0."""

    name = "shifted"

    def __init__(self, dx: float, mask: str = "gt") -> None:
        self.oracle = build_detector("oracle")
        self.dx, self.mask = dx, mask

    def predict(self, image, prompts, *, depth=None, intrinsics=None, ground_truth=None, top_k=1):
        preds = self.oracle.predict(image, prompts, ground_truth=ground_truth, top_k=top_k)
        out = []
        for p in preds:
            m = p.mask if self.mask == "gt" else np.roll(p.mask, 48, axis=1)
            out.append(GraspPrediction(p.grasps.translated(self.dx, 0), m))
        return out


@pytest.mark.parametrize("prompt", ["10points", "box", "1point"])
def test_oracle_scores_one(prompt):
    res = evaluate(build_detector("oracle"), SPLITS, prompt=prompt, seed=0, top_k=(1, 5), dataset_name="toy")
    d = res.to_dict()
    assert d["base"] == d["new"] == d["h"] == 1.0
    assert d["samples"] == {"base": 6, "new": 4}
    assert d["top_k"]["5"]["h"] == 1.0


def test_shifted_predictor_scores_zero_and_wrong_mask_fails():
    assert evaluate(Shifted(40.0), SPLITS, seed=0).to_dict()["h"] == 0.0
    # Right grasps, wrong object: a failure when the mask rule is asked for, reported either way.
    res = evaluate(Shifted(0.0, mask="other"), SPLITS, seed=0, metric_kwargs={"mask_iou_threshold": 0.5})
    assert res.base == 0.0 and res.details["wrong_object"]["base"] == 6
    res = evaluate(Shifted(0.0, mask="other"), SPLITS, seed=0)
    assert res.base == 1.0 and res.details["wrong_object"]["base"] == 6
    assert res.details["mean_mask_iou"]["base"] < 0.5
    # A small shift stays within the IoU threshold: the metric is not trivially 0.
    assert evaluate(Shifted(2.0), SPLITS, seed=0).base == 1.0


class FirstWrong:
    """The oracle's best grasp pushed behind a far-off one: a top-1 miss that the top-2 finds."""

    name = "first_wrong"

    def __init__(self) -> None:
        self.oracle = build_detector("oracle")

    def predict(self, image, prompts, *, depth=None, intrinsics=None, ground_truth=None, top_k=1):
        out = []
        for p in self.oracle.predict(image, prompts, ground_truth=ground_truth, top_k=top_k):
            g = p.grasps
            far = g[np.arange(1)].translated(45.0, 45.0)
            both = Grasps(np.concatenate([far.center, g.center]), np.concatenate([far.angle, g.angle]),
                          np.concatenate([far.width, g.width]), np.concatenate([far.jaw, g.jaw]),
                          np.concatenate([far.quality, g.quality]))
            out.append(GraspPrediction(both, p.mask))
        return out


def test_pictures_show_each_sample_named_by_its_outcome(tmp_path):
    from PIL import Image

    from graspsam.evaluation.pictures import first_match_rank, sample_picture

    res = evaluate(Shifted(40.0), SPLITS, seed=0, pictures=tmp_path / "shifted")
    names = sorted(p.name for p in (tmp_path / "shifted").iterdir())
    expected = [f"base_{i:05d}_miss.jpg" for i in range(6)] + [f"new_{i:05d}_miss.jpg" for i in range(4)]
    assert names == sorted(expected)
    assert res.h() == 0.0
    evaluate(build_detector("oracle"), SPLITS, seed=0, pictures=tmp_path / "oracle")
    assert all(p.name.endswith("_hit.jpg") for p in (tmp_path / "oracle").iterdir())
    picture = np.asarray(Image.open(tmp_path / "oracle" / "base_00000_hit.jpg"))
    assert picture.shape[1] == 96 and picture.shape[0] > 96  # the image under a title strip

    # The headline k names the file; the picture says where the first match ranks.
    evaluate(FirstWrong(), SPLITS, seed=0, top_k=(1, 2), pictures=tmp_path / "first_wrong")
    assert all(p.name.endswith("_miss.jpg") for p in (tmp_path / "first_wrong").iterdir())
    sample = SPLITS["base"][0]
    truth = [GroundTruth(sample["mask"], sample["grasps"])]
    box = [make_prompt(sample, "box", 0, "base", 0)]
    pred = FirstWrong().predict(sample["image"], box, ground_truth=truth, top_k=2)[0]
    assert first_match_rank(pred.grasps, sample["grasps"], 2) == 2
    assert first_match_rank(pred.grasps, sample["grasps"], 1) is None
    shifted = Shifted(40.0).predict(sample["image"], box, ground_truth=truth, top_k=2)[0]
    assert first_match_rank(shifted.grasps, sample["grasps"], 5) is None
    drawn = sample_picture(sample["image"], None, pred, sample["grasps"], top_k=2, title="t")
    plain = sample_picture(sample["image"], None, GraspPrediction(Grasps.empty()), sample["grasps"],
                           top_k=2, title="t")
    assert drawn.shape == plain.shape and (drawn != plain).any()
    with pytest.raises(ValueError, match="HWC uint8"):
        sample_picture(sample["image"][..., 0], None, pred, sample["grasps"], top_k=1)


def test_prompts_are_seeded_and_inside_the_object():
    s = SPLITS["base"][0]
    a = make_prompt(s, "5points", seed=3, split="base", index=0)
    b = make_prompt(s, "5points", seed=3, split="base", index=0)
    c = make_prompt(s, "5points", seed=4, split="base", index=0)
    np.testing.assert_array_equal(a.point_coords, b.point_coords)
    assert not np.array_equal(a.point_coords, c.point_coords)
    xy = a.point_coords.astype(int)
    assert s["mask"][xy[:, 1], xy[:, 0]].all()
    box = make_prompt(s, "box", seed=0, split="base", index=0).box
    ys, xs = np.nonzero(s["mask"])
    np.testing.assert_array_equal(box, [xs.min(), ys.min(), xs.max(), ys.max()])


def test_text_prompts_go_through_the_grounder():
    class Grounder:
        def __init__(self):
            self.calls = []

        def __call__(self, image, text):
            self.calls.append(text)

            class Found:
                boxes = np.array([[0, 0, 10, 10]], np.float32)

                def __len__(self):
                    return 1

            return Found()

    from graspsam.evaluation.engine import TextPrompts

    g = Grounder()
    res = evaluate(build_detector("oracle"), SPLITS, prompt="text", text_prompts=TextPrompts(g))
    assert g.calls == ["block"] * 10 and res.base == 1.0


def test_table_layout_and_json(tmp_path):
    r1 = evaluate(build_detector("oracle"), SPLITS, dataset_name="Grasp-Anything")
    r2 = evaluate(Shifted(40.0), SPLITS, dataset_name="Grasp-Anything")
    table = format_table([r1, r2])
    lines = table.splitlines()
    assert "Grasp-Anything" in lines[1] and "Base" in lines[2] and "New" in lines[2] and " H" in lines[2]
    assert lines[4].split()[0] == "oracle" and "1.00 1.00 1.00" in lines[4]
    assert "0.00 0.00 0.00" in lines[5]
    json.dumps(r1.to_dict())


class LeftClicksOnly:
    """The oracle when the prompt's first click lies left of the object's centre, nothing otherwise:
    its rate depends on where the clicks fall, as a real model's does."""

    name = "left_clicks"

    def __init__(self) -> None:
        self.oracle = build_detector("oracle")

    def predict(self, image, prompts, *, depth=None, intrinsics=None, ground_truth=None, top_k=1):
        preds = self.oracle.predict(image, prompts, ground_truth=ground_truth, top_k=top_k)
        out = []
        for p, pred, gt in zip(prompts, preds, ground_truth):
            centre = np.nonzero(gt.mask)[1].mean()
            left = p.point_coords is not None and p.point_coords[0, 0] < centre
            out.append(pred if left else GraspPrediction(Grasps.empty(), pred.mask))
        return out


def test_mean_over_seeds_averages_each_draw():
    from graspsam.evaluation.engine import mean_over_seeds

    runs = [evaluate(LeftClicksOnly(), SPLITS, prompt="1point", seed=s, top_k=(1, 5)) for s in range(4)]
    rates = [r.rates["base"][1] for r in runs]
    assert len(set(rates)) > 1  # the draws differ, so the mean says more than one of them
    m = mean_over_seeds(runs)
    assert m.rates["base"][1] == pytest.approx(np.mean(rates))
    assert m.rates["new"][5] == pytest.approx(np.mean([r.rates["new"][5] for r in runs]))
    assert m.details["seeds"] == [0, 1, 2, 3]
    assert m.details["rates_by_seed"]["base"]["1"] == rates
    assert m.samples == runs[0].samples and "per_sample" not in m.details
    json.dumps(m.to_dict())
    with pytest.raises(ValueError, match="each seed once"):
        mean_over_seeds([runs[0], runs[0]])
    other = evaluate(LeftClicksOnly(), SPLITS, prompt="10points", seed=5)
    with pytest.raises(ValueError, match="different cells"):
        mean_over_seeds([runs[0], other])
    with pytest.raises(ValueError, match="at least one"):
        mean_over_seeds([])
