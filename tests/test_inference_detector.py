"""The ``graspsam`` detector in the evaluation registry, and its checkpoint loader."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from graspsam.inference.detector import GraspDetector
from graspsam.inference.detector_registry import build_detector, list_detectors
from graspsam.inference.graspsam_detector import GraspSAMDetector, is_graspsam_checkpoint
from graspsam.structures.prompts import Prompt


def test_registered_and_runs_a_batch() -> None:
    assert "graspsam" in list_detectors()
    torch.manual_seed(0)
    det = build_detector("graspsam", model="graspsam_tiny_rein")
    assert isinstance(det, GraspSAMDetector) and isinstance(det, GraspDetector)
    img = np.random.default_rng(0).integers(0, 256, (64, 96, 3), dtype=np.uint8)
    preds = det.predict(img, [Prompt(point_coords=[[20, 30]]), Prompt(box=[10, 10, 60, 50])], top_k=2)
    assert len(preds) == 2
    for p in preds:
        assert p.mask.shape == (64, 96) and p.mask.dtype == bool
        assert len(p.grasps) <= 2 and "encode" in p.timings
    assert det.predict(img, []) == []


def test_unknown_model_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="unknown model 'graspsam_nope'"):
        build_detector("graspsam", model="graspsam_nope")


def test_checkpoint_path_builds_graspsam_detector(tmp_path) -> None:
    from graspsam.modeling.registry import build_graspsam
    from graspsam.modeling.serialization import save_graspsam

    torch.manual_seed(0)
    save_graspsam(build_graspsam("graspsam_tiny_none"), tmp_path / "ckpt", self_contained=True)
    assert is_graspsam_checkpoint(tmp_path / "ckpt")
    assert is_graspsam_checkpoint(tmp_path / "ckpt" / "model.safetensors")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "config.json").write_text('{"format": "something-else"}')
    assert not is_graspsam_checkpoint(tmp_path / "other")
    det = build_detector(str(tmp_path / "ckpt"))
    assert isinstance(det, GraspSAMDetector)
    img = np.zeros((40, 40, 3), np.uint8)
    assert len(det.predict(img, [Prompt(point_coords=[[5, 5]])])) == 1


def test_an_unknown_detector_option_is_an_error_naming_it():
    from graspsam.inference.detector_registry import build_detector

    with pytest.raises(ValueError, match=r"no option.*mask_gat"):
        build_detector("graspsam", model="graspsam_tiny_rein", mask_gat=True)
    with pytest.raises(ValueError, match=r"oracle detector has no option.*sed"):
        build_detector("oracle", sed=3)
    # What `graspsam eval` passes to every model is taken even where it has no use.
    assert build_detector("oracle", seed=1, device="cpu", sam_backbone="mobile_sam").name == "oracle"
    assert build_detector("graspsam", model="graspsam_tiny_rein", sam_backbone="mobile_sam")


def test_a_registered_model_name_is_a_detector_too() -> None:
    """``--model graspsam_default`` names the model the ``graspsam`` detector runs, the same spelling
    ``load_model`` takes; an unknown name lists what is known."""
    torch.manual_seed(0)
    det = build_detector("graspsam_tiny_rein")
    torch.manual_seed(0)
    ref = build_detector("graspsam", model="graspsam_tiny_rein")
    assert isinstance(det, GraspSAMDetector)
    img = np.random.default_rng(1).integers(0, 256, (48, 48, 3), dtype=np.uint8)
    (a,), (b,) = (d.predict(img, [Prompt(box=[5, 5, 40, 40])]) for d in (det, ref))
    np.testing.assert_array_equal(a.mask, b.mask)
    np.testing.assert_array_equal(a.grasps.center, b.grasps.center)
    with pytest.raises(ValueError, match=r"unknown detector 'graspsam_nope'.*registered model"):
        build_detector("graspsam_nope")
