"""Text prompts through a tiny random Grounding DINO (real transformers code path, nothing downloaded)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("transformers")

from graspsam.inference.language import (
    CATEGORY_AGNOSTIC_PROMPT,
    GroundingDINO,
    LanguageModelUnavailable,
    NoObjectDetected,
    category_agnostic_boxes,
    normalize_caption,
)
from graspsam.inference.predictor import GraspPredictor
from inference_standin import StandInGraspSAM, tiny_grounding_dino


@pytest.fixture(scope="module")
def gdino_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    model, processor = tiny_grounding_dino()
    path = tmp_path_factory.mktemp("gdino")
    model.save_pretrained(path)
    processor.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def grounder(gdino_dir: Path) -> GroundingDINO:
    # Random weights score every query near 1, so threshold 0.3 keeps boxes; loaded from the folder,
    # i.e. through from_pretrained(local_files_only=True), the path a user's downloaded weights take.
    return GroundingDINO(gdino_dir, box_threshold=0.3, text_threshold=0.0, max_boxes=5, nms_iou=None)


def _image() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (96, 128, 3), dtype=np.uint8)


def test_caption_normalisation() -> None:
    assert normalize_caption("  A Rigid   Object ") == "a rigid object."
    assert normalize_caption(CATEGORY_AGNOSTIC_PROMPT) == "a rigid object."


def test_text_to_boxes_in_image_pixels(grounder: GroundingDINO) -> None:
    found = grounder(_image(), "the red mug")
    assert 1 <= len(found) <= 5 and found.text == "the red mug."
    assert found.boxes.shape == (len(found), 4)
    assert (found.boxes[:, [0, 2]] >= 0).all() and (found.boxes[:, [0, 2]] <= 128).all()
    assert (found.boxes[:, [1, 3]] >= 0).all() and (found.boxes[:, [1, 3]] <= 96).all()
    assert (np.diff(found.scores) <= 0).all()  # best first


def test_text_prompt_becomes_box_prompt(grounder: GroundingDINO) -> None:
    pred = GraspPredictor(StandInGraspSAM(), text_detector=grounder)
    pred.set_image(_image())
    res = pred.predict(text="red mug", top_k=2)
    found = grounder(_image(), "red mug")
    assert res.prompt.kind == "box"
    np.testing.assert_allclose(res.prompt.box, found.boxes[0])
    assert res.detection["text"] == "red mug." and res.detection["score"] == pytest.approx(found.scores[0])
    # The stand-in grasps the box centre, so the text prompt reached the model as that box.
    centre = (found.boxes[0, :2] + found.boxes[0, 2:]) / 2
    assert np.abs(res.grasps.center[0] - centre).max() <= 4 / pred.image_state.scale[0]


def test_category_agnostic_every_box_is_a_prompt(grounder: GroundingDINO) -> None:
    pred = GraspPredictor(StandInGraspSAM(), text_detector=grounder)
    pred.set_image(_image())
    results = pred.predict_all_objects()
    found = category_agnostic_boxes(_image(), grounder)
    assert len(results) == len(found) >= 1
    for r, box in zip(results, found.boxes):
        np.testing.assert_allclose(r.prompt.box, box)
        assert r.detection["text"] == "a rigid object."


def test_no_box_is_a_failure(gdino_dir: Path) -> None:
    # Scores are sigmoids (< 1); threshold 1 keeps nothing: the run must fail loudly, not return [].
    strict = GroundingDINO(gdino_dir, box_threshold=1.0)
    pred = GraspPredictor(StandInGraspSAM(), text_detector=strict)
    pred.set_image(_image())
    with pytest.raises(NoObjectDetected, match="no object detected"):
        pred.predict_all_objects()
    with pytest.raises(NoObjectDetected):
        pred.predict(text="mug")
    with pytest.raises(NoObjectDetected):
        category_agnostic_boxes(_image(), strict)


@pytest.fixture
def hub_state(monkeypatch: pytest.MonkeyPatch):
    """The process-wide offline switches and memo, restored after the test."""
    import huggingface_hub.constants as hub_constants

    from graspsam.inference import language

    monkeypatch.setattr(language, "_UNREACHABLE", {})
    monkeypatch.setattr(hub_constants, "HF_HUB_OFFLINE", False)
    # No test opens a connection: the hub probe answers "reachable" unless a test says otherwise.
    monkeypatch.setattr(language, "hub_reachable", lambda timeout=language.HUB_PROBE_SECONDS: True)
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    monkeypatch.setenv("GRASPSAM_OFFLINE", "0")
    return hub_constants


def test_offline_hub_id_fails_clearly(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, hub_state) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path))
    with pytest.raises(LanguageModelUnavailable, match=r"not in the local HuggingFace cache.*HF_HUB_OFFLINE"):
        GroundingDINO("IDEA-Research/grounding-dino-tiny")


def test_missing_or_bad_folder(tmp_path: Path) -> None:
    with pytest.raises(LanguageModelUnavailable, match="does not exist"):
        GroundingDINO(tmp_path / "nothing-here")
    (tmp_path / "empty").mkdir()
    with pytest.raises(LanguageModelUnavailable, match="not a Grounding DINO"):
        GroundingDINO(tmp_path / "empty")


def test_bad_arguments(grounder: GroundingDINO) -> None:
    with pytest.raises(ValueError, match="threshold"):
        GroundingDINO(model=grounder.model, processor=grounder.processor, box_threshold=2)
    with pytest.raises(ValueError, match="processor"):
        GroundingDINO(model=grounder.model)
    with pytest.raises(ValueError, match="non-empty"):
        grounder(_image(), "  ")
    with pytest.raises(ValueError, match="HWC uint8"):
        grounder(np.zeros((4, 4), np.uint8), "mug")


def _failing_hub(monkeypatch: pytest.MonkeyPatch) -> list[bool]:
    """Every from_pretrained fails as an unreachable hub does; returns the local_files_only of each call."""
    import transformers

    calls: list[bool] = []

    def fail(path: str, local_files_only: bool = False, **kwargs: object) -> None:
        calls.append(local_files_only)
        raise OSError(f"cannot reach the hub for {path}")

    monkeypatch.setattr(transformers.GroundingDinoForObjectDetection, "from_pretrained", fail)
    return calls


def test_unreachable_hub_is_tried_once_then_offline(monkeypatch: pytest.MonkeyPatch, hub_state) -> None:
    import os

    calls = _failing_hub(monkeypatch)
    with pytest.raises(LanguageModelUnavailable, match="hub could not be reached"):
        GroundingDINO("some-org/some-model")
    assert calls == [True, False]  # the local cache, then the hub once
    assert os.environ["HF_HUB_OFFLINE"] == "1" and hub_state.HF_HUB_OFFLINE is True
    for _ in range(3):
        with pytest.raises(LanguageModelUnavailable, match="hub could not be reached"):
            GroundingDINO("some-org/some-model")
    assert calls == [True, False]  # remembered: the hub is not asked again


def test_graspsam_offline_never_asks_the_hub(monkeypatch: pytest.MonkeyPatch, hub_state) -> None:
    calls = _failing_hub(monkeypatch)
    monkeypatch.setenv("GRASPSAM_OFFLINE", "1")
    with pytest.raises(LanguageModelUnavailable, match="GRASPSAM_OFFLINE"):
        GroundingDINO("some-org/some-model")
    assert calls == [True] and hub_state.HF_HUB_OFFLINE is True


def test_pickle_only_folder_is_refused_without_unpickling(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import pickle

    from graspsam.inference.language import PickleWeightsRefused

    calls = _failing_hub(monkeypatch)  # from_pretrained must not even be reached

    class Boom:
        def __reduce__(self):
            return (exec, ("raise SystemExit('unpickled')",))

    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "pytorch_model.bin").write_bytes(pickle.dumps(Boom()))
    with pytest.raises(PickleWeightsRefused, match=r"pytorch_model\.bin.*only safetensors") as info:
        GroundingDINO(tmp_path)
    assert "weights_only" not in str(info.value) and calls == []


def test_an_unreachable_hub_fails_at_once_without_the_hub_retries(monkeypatch: pytest.MonkeyPatch,
                                                                  hub_state) -> None:
    """The first text prompt on a machine that cannot reach the hub: one short probe instead of
    huggingface_hub's retries, then the process is offline and the answer is remembered."""
    from graspsam.inference import language

    calls = _failing_hub(monkeypatch)
    probes: list[float] = []
    monkeypatch.setattr(language, "hub_reachable", lambda timeout=language.HUB_PROBE_SECONDS:
                        probes.append(timeout) or False)
    with pytest.raises(LanguageModelUnavailable, match=r"no connection to huggingface\.co:443"):
        GroundingDINO("some-org/some-model")
    assert calls == [True] and probes == [language.HUB_PROBE_SECONDS]  # the cache only, no download
    assert hub_state.HF_HUB_OFFLINE is True
    with pytest.raises(LanguageModelUnavailable):
        GroundingDINO("some-org/some-model")
    assert calls == [True] and len(probes) == 1


def test_hub_address_follows_hf_endpoint(monkeypatch: pytest.MonkeyPatch) -> None:
    from graspsam.inference.language import hub_address

    monkeypatch.delenv("HF_ENDPOINT", raising=False)
    assert hub_address() == ("huggingface.co", 443)
    monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:8123")
    assert hub_address() == ("127.0.0.1", 8123)
