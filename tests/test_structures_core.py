"""Prompt validation, the grasp geometry convention, the detector registry and the CLI dispatcher."""

from __future__ import annotations

import json

import numpy as np
import pytest

from graspsam.apps.cli import main
from graspsam.inference.detector import GroundTruth
from graspsam.inference.detector_registry import build_detector
from graspsam.structures.grasps import Grasps, wrap_angle
from graspsam.structures.prompts import Prompt, PromptError
from graspsam.utils.io import write_json


def test_prompt_defaults_labels_to_foreground():
    p = Prompt(point_coords=[[3, 4], [5, 6]])
    assert p.point_labels.tolist() == [1, 1]
    assert p.kind == "points"


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({}, "no prompt"),
        ({"point_coords": [[1, 2, 3]]}, "shape"),
        ({"point_coords": [[1, 2]], "point_labels": [1, 0]}, "point_labels"),
        ({"point_coords": [[1, 2]], "point_labels": [2]}, "foreground"),
        ({"box": [5, 5, 1, 1]}, "x_max"),
        ({"box": [1, 2, 3]}, "4 finite"),
        ({"text": "mug", "box": [0, 0, 1, 1]}, "cannot be combined"),
        ({"text": "  "}, "non-empty"),
    ],
)
def test_prompt_rejects_bad_input(kwargs, message):
    with pytest.raises(PromptError, match=message):
        Prompt(**kwargs)


def test_prompt_outside_image_names_the_point():
    p = Prompt(point_coords=[[1, 1], [50, 3]])
    with pytest.raises(PromptError, match="point 1"):
        p.check_inside(height=20, width=40)
    Prompt(box=[0, 0, 40, 20]).check_inside(height=20, width=40)


def test_grasp_axis_is_counter_clockwise_on_screen():
    # 90 degrees CCW on screen points up, i.e. towards negative y.
    g = Grasps([[50, 50]], np.pi / 2 - 1e-9, width=20, jaw=4, quality=1)
    c = g.corners[0]
    np.testing.assert_allclose(c[1] - c[0], [0, -20], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(c[2] - c[1]), 4)


def test_corners_round_trip_and_angle_wrap():
    g = Grasps([[10, 20], [30, 40]], [0.3, 2.0], [40, 10], [10, 5], [0.9, 0.1])
    h = Grasps.from_corners(g.corners, g.quality)
    np.testing.assert_allclose(h.center, g.center)
    np.testing.assert_allclose(h.angle, wrap_angle([0.3, 2.0]))
    np.testing.assert_allclose(h.width, g.width)
    np.testing.assert_allclose(h.jaw, g.jaw)
    assert g.sorted().quality.tolist() == [0.9, 0.1]
    assert Grasps.from_dict(json.loads(json.dumps(g.to_dict()))).width.tolist() == [40, 10]


def test_negative_width_is_rejected():
    with pytest.raises(ValueError, match="non-negative"):
        Grasps([[0, 0]], 0, -1, 1, 1)


def test_oracle_returns_best_ground_truth_grasp():
    gt = GroundTruth(
        mask=np.ones((8, 8), bool), grasps=Grasps([[1, 1], [4, 4]], 0, [2, 3], 1, [0.2, 0.8])
    )
    oracle = build_detector("oracle")
    image = np.zeros((8, 8, 3), np.uint8)
    (pred,) = oracle.predict(image, [Prompt(point_coords=[[4, 4]])], ground_truth=[gt])
    assert pred.grasps.center.tolist() == [[4.0, 4.0]]
    with pytest.raises(ValueError, match="GroundTruth"):
        oracle.predict(np.zeros((8, 8, 3), np.uint8), [Prompt(point_coords=[[4, 4]])])


def test_unknown_detector_lists_known_names():
    with pytest.raises(ValueError, match="oracle"):
        build_detector("no-such-model")


def test_write_json_stdout_and_file(tmp_path, capsys):
    write_json({"a": np.float32(1.5), "b": np.arange(2)}, "-")
    assert json.loads(capsys.readouterr().out) == {"a": 1.5, "b": [0, 1]}
    write_json({"x": 1}, tmp_path / "sub" / "r.json")
    assert json.loads((tmp_path / "sub" / "r.json").read_text()) == {"x": 1}


def test_cli_without_command_prints_help(capsys):
    assert main([]) == 2
    assert "graspsam" in capsys.readouterr().out


def test_prompt_kinds_one_vocabulary_old_spellings_warn():
    import warnings

    from graspsam.data.prompts import PromptSampler
    from graspsam.sim.evaluate import prompt_clicks
    from graspsam.structures.prompts import PROMPT_KINDS, clicks_of, prompt_kind

    assert PROMPT_KINDS == ("1point", "3points", "5points", "10points", "box", "mixed", "text")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a current spelling never warns
        assert [prompt_kind(k) for k in PROMPT_KINDS] == list(PROMPT_KINDS)
    for old, new in (("points10", "10points"), ("10point", "10points"), ("point1", "1point"),
                     ("3point", "3points"), ("points5", "5points")):
        with pytest.warns(DeprecationWarning, match=new):
            assert prompt_kind(old) == new
    with pytest.raises(ValueError, match="10points"):
        prompt_kind("ten points")
    assert [clicks_of(k) for k in ("1point", "3points", "5points", "10points", "box")] == [1, 3, 5, 10, 0]
    with pytest.warns(DeprecationWarning):
        old = PromptSampler("10point", seed=0)
    assert old.mode == "10points" and old.num_points == 10
    mask = np.zeros((20, 20), bool)
    mask[5:15, 5:15] = True
    assert np.array_equal(old(mask, 3).point_coords, PromptSampler("10points", seed=0)(mask, 3).point_coords)
    with pytest.warns(DeprecationWarning):
        assert prompt_clicks("points10") == 10
