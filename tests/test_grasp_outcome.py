"""The grasp-outcome model (crops, finger test, files), the reranker and its training."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest
import torch

from graspsam.inference.candidates import fit_to_mask, sample_grasps_on_mask
from graspsam.inference.detector import GraspPrediction
from graspsam.inference.detector_registry import build_detector, register_detector
from graspsam.inference.reranker import GraspReranker, RerankedDetector
from graspsam.modeling.grasp_outcome import (
    GraspOutcomeConfig,
    GraspOutcomeNet,
    fingers_blocked,
    grasp_crops,
    load_grasp_outcome,
    prompt_points,
    save_grasp_outcome,
)
from graspsam.modeling.weights import CheckpointError
from graspsam.structures.grasps import Grasps
from graspsam.structures.prompts import Prompt

FOCAL = 300.0  # pixels: at 0.6 m, 500 px per metre
K = np.array([[FOCAL, 0, 64], [0, FOCAL, 64], [0, 0, 1.0]])


def _scene(size: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """Table at 0.6 m, a 4 cm tall box (0.56 m) at x 54-74, y 44-84: 2 cm wide, 8 cm long."""
    depth = np.full((size, size), 0.6, dtype=np.float32)
    mask = np.zeros((size, size), dtype=bool)
    mask[44:84, 59:69] = True
    depth[mask] = 0.56
    return depth, mask


def _grasp(x: float, y: float, angle: float, width_m: float = 0.06) -> Grasps:
    return Grasps(np.array([[x, y]]), angle, width_m * FOCAL / 0.56, 0.024 * FOCAL / 0.56, 1.0)


def test_crop_channels_follow_the_geometry():
    depth, mask = _scene()
    cfg = GraspOutcomeConfig()
    crop = grasp_crops(depth, mask, _grasp(64, 64, 0.0), FOCAL, cfg)[0]
    assert crop.shape == (4, cfg.cells, cfg.cells)
    c = cfg.cells // 2
    cell_m = cfg.crop_size_m / cfg.cells
    # The box is 2 cm across the closing axis (x): ~2.4 cells at the centre are on it, the table beside.
    assert abs(float(crop[0, c, c])) < 1e-6 and float(crop[1, c, c]) == 1.0
    assert float(crop[0, c, c + 8]) == pytest.approx(-0.04 / cfg.height_scale_m, abs=1e-5)
    assert float(crop[1, c, c + 8]) == 0.0
    # Along y the box reaches 4 cm each way: still on it 3 cm away.
    assert float(crop[1, c + int(0.03 / cell_m), c]) == 1.0
    # Pads at +- (opening / 2 + thickness / 2) = +-3.6 cm, 1.2 cm thick, 2.4 cm across.
    pad_cells = np.nonzero(crop[2, c].numpy())[0]
    centre_m = (pad_cells + 0.5) * cell_m - cfg.crop_size_m / 2
    assert (centre_m < 0).any() and (centre_m > 0).any()
    assert ((np.abs(centre_m) > 0.030) & (np.abs(centre_m) < 0.042)).all()
    assert float(crop[2, c + int(0.02 / cell_m), pad_cells[0]]) == 0.0  # beyond the finger's width
    assert float(crop[3, c, c]) == 1.0 and float(crop[3, c, c + int(0.035 / cell_m)]) == 0.0


def test_crops_turn_with_the_image():
    """Rotating the image 90 deg counter-clockwise and the grasp with it gives the same crop."""
    depth, mask = _scene()
    depth[20:30, 90:100] = 0.5  # something off-centre, so the crop is not symmetric
    g = _grasp(60.3, 70.7, 0.4)
    a = grasp_crops(depth, mask, g, FOCAL)
    w = depth.shape[1]
    (x, y), = g.center
    turned = Grasps(np.array([[y, w - x]]), g.angle + math.pi / 2, g.width, g.jaw, 1.0)
    turn = np.ascontiguousarray(np.rot90(depth)), np.ascontiguousarray(np.rot90(mask))
    b = grasp_crops(*turn, turned, FOCAL)
    # Angles wrap to [-90, 90) deg, so the turned grasp closes in the opposite direction: the same
    # crop turned by 180 deg (the model is trained with both flips).
    assert torch.allclose(a, b.flip(2).flip(3), atol=1e-4)
    assert not torch.allclose(a, b, atol=1e-2)
    other = grasp_crops(depth, mask, Grasps(g.center, g.angle + 0.8, g.width, g.jaw, 1.0), FOCAL)
    assert not torch.allclose(a, other, atol=1e-2)


def test_prompt_channel_marks_the_clicks_in_the_crop_frame():
    depth, mask = _scene()
    cfg = GraspOutcomeConfig(prompt_channel=True)
    cell_m = cfg.crop_size_m / cfg.cells
    px_per_m = FOCAL / 0.56
    g = _grasp(64, 64, 0.0)
    # One click 3 cm along the closing axis (+x), one 2 cm across it (image y down = crop v).
    clicks = np.array([[64 + 0.03 * px_per_m, 64.0], [64.0, 64 + 0.02 * px_per_m]])
    crop = grasp_crops(depth, mask, g, FOCAL, cfg, clicks)
    assert crop.shape == (1, 5, cfg.cells, cfg.cells)
    assert torch.equal(crop[:, :4], grasp_crops(depth, mask, g, FOCAL))  # the other channels unchanged
    ch = crop[0, 4].numpy()
    c = cfg.cells // 2
    assert ch.max() <= 1.0 and ch[c, c] < 0.3  # 2 cm (two sigmas) from the nearest click
    along = ch[c - 1:c + 1].max(0)  # the row through the centre: the first click's bump along x
    assert (np.argmax(along) + 0.5) * cell_m - cfg.crop_size_m / 2 == pytest.approx(0.03, abs=cell_m)
    across = ch[:, c - 1:c + 1].max(1)
    assert (np.argmax(across) + 0.5) * cell_m - cfg.crop_size_m / 2 == pytest.approx(0.02, abs=cell_m)
    with pytest.raises(ValueError, match="reads the prompt"):
        grasp_crops(depth, mask, g, FOCAL, cfg)


def test_prompt_points_are_the_positive_clicks_or_the_box_centre():
    clicks = Prompt(point_coords=np.array([[1.0, 2.0], [5.0, 6.0]]), point_labels=np.array([1, 0]))
    assert np.allclose(prompt_points(clicks), [[1.0, 2.0]])
    assert np.allclose(prompt_points(Prompt(box=np.array([10.0, 20.0, 30.0, 60.0]))), [[20.0, 40.0]])
    with pytest.raises(ValueError, match="positive clicks or a box"):
        prompt_points(Prompt(point_coords=np.array([[1.0, 2.0]]), point_labels=np.array([0])))


def test_a_prompt_reading_reranker_needs_the_prompt_and_uses_it():
    depth, mask = _scene()
    torch.manual_seed(0)
    reranker = GraspReranker(GraspOutcomeNet(GraspOutcomeConfig(prompt_channel=True)), candidates=16)
    g = _grasp(64, 64, 0.0)
    with pytest.raises(ValueError, match="pass prompt="):
        reranker.rerank(g, mask, depth, K)
    top = Prompt(point_coords=np.array([[64.0, 50.0]]), point_labels=np.array([1]))
    bottom = {"point_coords": [[64.0, 78.0]], "point_labels": [1]}
    a = reranker.rerank(g, mask, depth, K, prompt=top)
    b = reranker.rerank(g, mask, depth, K, prompt=bottom)
    assert len(a) == len(b) == 16 + 2 and not np.allclose(a.quality, b.quality)
    # A text prompt (grounded by the detector): the mask's centroid stands for the click.
    text = reranker.rerank(g, mask, depth, K, prompt=Prompt(text="the box"))
    centroid = Prompt(point_coords=np.array([[64.0, 64.0]]), point_labels=np.array([1]))
    assert np.allclose(text.quality, reranker.rerank(g, mask, depth, K, prompt=centroid).quality)
    with pytest.raises(ValueError, match="positive clicks or a box"):
        reranker.rerank(g, None, depth, K, prompt=Prompt(text="the box"))


def test_fingers_blocked_by_a_neighbour_under_a_pad():
    depth, mask = _scene()
    g = _grasp(64, 64, 0.0)
    assert not bool(fingers_blocked(grasp_crops(depth, mask, g, FOCAL))[0])
    # A neighbour as tall as the box right where the +x pad lands (3.6 cm = 18 px at 500 px/m).
    depth[56:72, 80:86] = 0.56
    assert bool(fingers_blocked(grasp_crops(depth, mask, g, FOCAL))[0])
    # A wider opening puts the pad beyond it.
    assert not bool(fingers_blocked(grasp_crops(depth, mask, _grasp(64, 64, 0.0, 0.11), FOCAL))[0])


@pytest.mark.parametrize("bad, message", [
    (lambda d, m: (d * 1000, m, FOCAL), "millimetres"),
    (lambda d, m: ((d * 1000).astype(np.uint16), m, FOCAL), "float metres"),
    (lambda d, m: (d, m[:-1], FOCAL), "mask shape"),
    (lambda d, m: (d, m, 0.0), "focal"),
    (lambda d, m: (np.full_like(d, np.nan), m, FOCAL), "no valid"),
])
def test_crop_inputs_are_checked(bad, message):
    depth, mask = _scene()
    with pytest.raises(ValueError, match=message):
        d, m, focal = bad(depth, mask)
        grasp_crops(d, m, _grasp(64, 64, 0.0), focal)


def test_save_and_load_round_trip(tmp_path):
    torch.manual_seed(0)
    model = GraspOutcomeNet(GraspOutcomeConfig(cells=16, width=4)).eval()
    path = save_grasp_outcome(model, tmp_path / "m.safetensors", extra={"training": {"note": 1}})
    loaded = load_grasp_outcome(path)
    x = torch.randn(3, 4, 16, 16)
    assert np.allclose(model.predict_proba(x), loaded.predict_proba(x))
    assert loaded.config == model.config and loaded.header["training"] == {"note": 1}
    with pytest.raises(ValueError, match="expected crops"):
        loaded(torch.randn(2, 4, 48, 48))


def test_loading_refuses_what_is_not_an_outcome_model(tmp_path):
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(CheckpointError, match="not a grasp-outcome model"):
        load_grasp_outcome(tmp_path / "other.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a file")
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_grasp_outcome(tmp_path / "junk.safetensors")
    with pytest.raises(CheckpointError, match="not found"):
        load_grasp_outcome(tmp_path / "missing.safetensors")
    with pytest.raises(CheckpointError, match="no bundled grasp-outcome model 'nope'"):
        load_grasp_outcome("nope")
    with pytest.raises(ValueError, match="unknown grasp-outcome config"):
        GraspOutcomeConfig.from_dict({"cells": 16, "fingers": 3})


class _OpeningScorer(GraspOutcomeNet):
    """Success probability grows with the closing region's area (the opening): a known ranking."""

    def predict_proba(self, crops, batch_size=512):
        return crops[:, 3].mean(dim=(1, 2)).numpy() / 10 + 0.5


def test_rerank_orders_candidates_by_the_model_and_blocked_last():
    depth, mask = _scene()
    depth[56:72, 80:86] = 0.56  # a neighbour: some candidates' pads land on it
    scorer = _OpeningScorer(GraspOutcomeConfig())
    reranker = GraspReranker(scorer, candidates=32, seed=3)
    given = Grasps(np.array([[64.0, 64.0], [10.0, 10.0]]), np.array([0.0, 1.0]), np.array([40.0, 30.0]), 8.0,
                   np.array([0.9, 0.5]))
    out = reranker.rerank(given, mask, depth, K)
    assert len(out) == 32 + 2 * len(given)
    crops = grasp_crops(depth, mask, out, FOCAL)
    off_mask = ~mask[out.center[:, 1].astype(int), out.center[:, 0].astype(int)]
    # The detector's grasp at (10, 10), fitted or not, is off the mask: it goes last with the blocked.
    assert off_mask.sum() == 2 and (out.center[off_mask] == 10.0).all()
    blocked = fingers_blocked(crops).numpy() | off_mask
    prob = scorer.predict_proba(crops)
    assert blocked.any() and not blocked.all()
    first_blocked = int(np.argmax(blocked))
    assert not blocked[:first_blocked].any() and blocked[first_blocked:].all()
    assert np.all(np.diff(prob[:first_blocked]) <= 1e-12)  # best first
    assert np.allclose(out.quality[:first_blocked], prob[:first_blocked])
    assert (out.quality[first_blocked:] == 0).all()
    again = reranker.rerank(given, mask, depth, K, top_k=5)
    assert len(again) == 5 and np.allclose(again.center, out.center[:5])  # seeded
    other = GraspReranker(scorer, candidates=32, seed=4).rerank(given, mask, depth, K)
    assert not np.allclose(np.sort(other.center[:, 0]), np.sort(out.center[:, 0]))
    # Without a mask there is nothing to sample over: only the detector's own grasps, reranked.
    alone = reranker.rerank(given, None, depth, K)
    assert len(alone) == 2 and {tuple(c) for c in alone.center} == {tuple(c) for c in given.center}


def test_rerank_inputs_are_checked():
    depth, mask = _scene()
    reranker = GraspReranker(GraspOutcomeNet(), candidates=4)
    g = _grasp(64, 64, 0.0)
    with pytest.raises(ValueError, match="intrinsics must be"):
        reranker.rerank(g, mask, depth, K[:2])
    with pytest.raises(ValueError, match="fx and fy must be positive"):
        reranker.rerank(g, mask, depth, (0.0, 300.0, 64.0, 64.0))
    assert len(reranker.rerank(g, mask, depth, (FOCAL, FOCAL, 64.0, 64.0))) == 4 + 2
    with pytest.raises(ValueError, match="mask shape"):
        reranker.rerank(g, mask[:10], depth, K)
    with pytest.raises(ValueError, match="candidates"):
        GraspReranker(GraspOutcomeNet(), candidates=-1)


def test_fit_to_mask_centres_and_opens_on_the_extent():
    depth, mask = _scene()
    g = Grasps(np.array([[61.0, 64.0], [5.0, 5.0]]), 0.0, 10.0, 8.0, 1.0)
    out = fit_to_mask(g, mask, depth, FOCAL, clearance=0.02)
    px_per_m = FOCAL / 0.56
    assert out.center[0, 0] == pytest.approx(64.0, abs=0.5)  # the box spans x 59-69
    assert out.width[0] == pytest.approx(10.5 + 0.02 * px_per_m, abs=1.0)
    assert np.allclose(out.center[1], [5.0, 5.0]) and out.width[1] == 10.0  # misses the mask: unchanged
    cands = sample_grasps_on_mask(mask, depth, FOCAL, 20, np.random.default_rng(0))
    assert len(cands) == 20 and mask[cands.center[:, 1].astype(int), cands.center[:, 0].astype(int)].all()


class _FixedDetector:
    name = "fixed"

    def __init__(self, mask):
        self.mask, self.calls = mask, []

    def predict(self, image, prompts, *, depth=None, intrinsics=None, ground_truth=None, top_k=1):
        self.calls.append(top_k)
        g = Grasps(np.array([[64.0, 64.0]]), 0.3, 30.0, 8.0, 0.7)
        return [GraspPrediction(grasps=g, mask=self.mask) for _ in prompts]


def test_reranked_detector_needs_depth_and_intrinsics():
    depth, mask = _scene()
    inner = _FixedDetector(mask)
    det = RerankedDetector(inner, GraspReranker(GraspOutcomeNet(), candidates=8))
    image = np.zeros((128, 128, 3), np.uint8)
    click = Prompt(point_coords=[[64.0, 64.0]])
    with pytest.raises(ValueError, match="intrinsics"):
        det.predict(image, [click], depth=depth)
    out = det.predict(image, [click, click], depth=depth[..., None], intrinsics=K, top_k=3)
    assert det.name == "fixed+rerank" and inner.calls == [10]
    assert len(out) == 2 and all(len(p.grasps) == 3 and np.array_equal(p.mask, mask) for p in out)
    # A neighbour stacked on the box, taken into the mask by the detector, is cut away by depth.
    depth[44:54, 59:69] = 0.52
    spread = mask.copy()
    inner.mask = spread
    cut = det.predict(image, [click], depth=depth, intrinsics=K, top_k=3)[0]
    assert not cut.mask[44:52].any() and cut.mask[56:83, 59:69].all() and spread[44:52, 59:69].all()
    on = cut.grasps.center.astype(int)
    assert cut.mask[on[:, 1], on[:, 0]].all()
    whole = RerankedDetector(inner, GraspReranker(GraspOutcomeNet(), candidates=8, depth_step=None))
    assert np.array_equal(whole.predict(image, [click], depth=depth, intrinsics=K)[0].mask, spread)


def test_build_detector_wraps_any_detector_with_rerank(tmp_path):
    _, mask = _scene()
    name = "test-fixed-for-rerank"
    register_detector(name)(lambda **kw: _FixedDetector(mask))
    small = GraspOutcomeNet(GraspOutcomeConfig(cells=16, width=4))
    path = save_grasp_outcome(small, tmp_path / "o.safetensors")
    det = build_detector(name, rerank=str(path))
    assert isinstance(det, RerankedDetector) and det.reranker.model.config.cells == 16
    assert isinstance(build_detector(name), _FixedDetector)


# --------------------------------------------------------------------------- training
def _write_trials(root, scenes: int = 12, negatives: bool = True) -> None:
    """A Grasp-Anything layout with depth, camera and both outcomes; success = grasp across the box."""
    from PIL import Image

    from graspsam.sim.writers import grasp_anything_tensor

    rng = np.random.default_rng(0)
    for sub in ("image", "mask", "depth", "camera", "grasp_label_positive", "grasp_label_negative", "splits"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    import tifffile

    keys = []
    for s in range(scenes):
        sha = f"{s:064x}"
        depth, mask = _scene()
        Image.fromarray(np.zeros((128, 128, 3), np.uint8)).save(root / "image" / f"{sha}.jpg")
        tifffile.imwrite(root / "depth" / f"{sha}.tiff", depth)
        (root / "camera" / f"{sha}.json").write_text(json.dumps({"camera": {"intrinsics": K.tolist()}}))
        buf = io.BytesIO()
        np.save(buf, mask.astype(np.uint8))
        (root / "mask" / f"{sha}_0.npy").write_bytes(buf.getvalue())
        centers = np.stack([rng.uniform(60, 68, 8), rng.uniform(48, 80, 8)], 1)
        across = Grasps(centers, rng.normal(0, 0.1, 8), 40.0, 12.0, 1.0)
        along = Grasps(centers, math.pi / 2 + rng.normal(0, 0.1, 8), 40.0, 12.0, 1.0)
        torch.save(grasp_anything_tensor(across, 1.0), root / "grasp_label_positive" / f"{sha}_0.pt")
        if negatives:
            torch.save(grasp_anything_tensor(along, -1.0), root / "grasp_label_negative" / f"{sha}_0.pt")
        keys.append(f"{sha}_0")
    (root / "splits" / "seen.txt").write_text("\n".join(keys) + "\n")
    (root / "splits" / "unseen.txt").write_text("")


def test_training_learns_the_outcome_and_writes_a_loadable_model(tmp_path):
    from graspsam.training.grasp_outcome import OutcomeTrainConfig, train_grasp_outcome

    pytest.importorskip("tifffile")
    _write_trials(tmp_path / "data", scenes=24)
    config = OutcomeTrainConfig(train=[str(tmp_path / "data")], test=[str(tmp_path / "data")],
                                output=str(tmp_path / "run" / "o.safetensors"), epochs=6, batch_size=32,
                                cells=16, width=8, lr=5e-3)
    metrics = train_grasp_outcome(config)
    assert metrics["trials"]["train"] == 2 * 8 * 20 and metrics["trials"]["val"] == 2 * 8
    assert metrics["success_share"]["train"] == 0.5
    assert len(metrics["history"]) == 6
    assert metrics["test_auc"][str(tmp_path / "data")] > 0.9  # across the box lifts, along it does not
    model = load_grasp_outcome(tmp_path / "run" / "o.safetensors")
    assert model.header["training"]["best_epoch"] == metrics["best_epoch"]
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["val_auc"] == metrics["val_auc"]


def test_training_needs_failed_trials(tmp_path):
    from graspsam.data.errors import DatasetError
    from graspsam.training.grasp_outcome import OutcomeTrainConfig, collect_trials

    pytest.importorskip("tifffile")
    _write_trials(tmp_path / "data", scenes=4, negatives=False)
    with pytest.raises(DatasetError, match="failed trials"):
        collect_trials(tmp_path / "data", "all", GraspOutcomeConfig(cells=16))
    with pytest.raises(ValueError, match="unknown grasp-outcome training key"):
        OutcomeTrainConfig.from_dict({"train": ["x"], "epoch": 3})
    with pytest.raises(ValueError, match="'train' is empty"):
        OutcomeTrainConfig.from_dict({"train": []})
    with pytest.raises(ValueError, match=r"grasp-outcome config .* does not exist"):
        OutcomeTrainConfig.from_yaml(tmp_path / "missing.yaml")
    (tmp_path / "list.yaml").write_text("- a\n- b\n")
    with pytest.raises(ValueError, match="must be a mapping"):
        OutcomeTrainConfig.from_yaml(tmp_path / "list.yaml")
    (tmp_path / "ok.yaml").write_text("train: [data]\nprompts: [points3, box]\n")
    loaded = OutcomeTrainConfig.from_yaml(tmp_path / "ok.yaml", {"epochs": 2})
    assert loaded.train == ["data"] and loaded.prompts == ["points3", "box"] and loaded.epochs == 2
    for bad in (["points0"], ["clicks"], ["text"]):
        with pytest.raises(ValueError, match=r"grasp-outcome training: (unknown prompt kind|a 'text')"):
            OutcomeTrainConfig.from_dict({"train": ["x"], "prompts": bad})
    with pytest.raises(ValueError, match="'prompts' is empty"):
        OutcomeTrainConfig.from_dict({"train": ["x"], "prompts": []})
    with pytest.raises(ValueError, match="depth_step must be > 0"):
        OutcomeTrainConfig.from_dict({"train": ["x"], "depth_step": 0})


def _write_two_box_scenes(root, boxes, scenes: int = 2, heights=(0.0, 0.0)) -> None:
    """Grasp-Anything-layout scenes of two boxes (``boxes``: (rows, cols) slices) on a table at 0.6 m,
    their tops ``heights`` metres above it; 2 won and 1 failed trial per box."""
    import tifffile
    from PIL import Image

    from graspsam.sim.writers import grasp_anything_tensor

    for sub in ("image", "mask", "depth", "camera", "grasp_label_positive", "grasp_label_negative", "splits"):
        (root / sub).mkdir(parents=True)
    keys = []
    for s_ in range(scenes):
        sha = f"{s_:064x}"
        depth = np.full((128, 128), 0.6, np.float32)
        for (rows, cols), h in zip(boxes, heights):
            depth[rows, cols] = 0.6 - h
        tifffile.imwrite(root / "depth" / f"{sha}.tiff", depth)
        (root / "camera" / f"{sha}.json").write_text(json.dumps({"camera": {"intrinsics": K.tolist()}}))
        Image.fromarray(np.zeros((128, 128, 3), np.uint8)).save(root / "image" / f"{sha}.jpg")
        for k, (rows, cols) in enumerate(boxes):
            mask = np.zeros((128, 128), np.uint8)
            mask[rows, cols] = 1
            np.save(root / "mask" / f"{sha}_{k}.npy", mask)
            cx = (cols.start + cols.stop) / 2
            g = Grasps(np.array([[cx, 60.0], [cx, 70.0]]), 0.0, 20.0, 8.0, 1.0)
            torch.save(grasp_anything_tensor(g, 1.0), root / "grasp_label_positive" / f"{sha}_{k}.pt")
            torch.save(grasp_anything_tensor(g[:1], -1.0), root / "grasp_label_negative" / f"{sha}_{k}.pt")
            keys.append(f"{sha}_{k}")
    (root / "splits" / "seen.txt").write_text("\n".join(keys) + "\n")
    (root / "splits" / "unseen.txt").write_text("")


class _SpreadingPredictor:
    """Every prompt gets both boxes (a mask that spread onto the neighbour); records the prompts."""

    def __init__(self, boxes) -> None:
        self.boxes, self.prompts = boxes, []

    def set_image(self, image):
        self.shape = image.shape[:2]

    def predict_batch(self, prompts):
        from types import SimpleNamespace

        self.prompts += list(prompts)
        both = np.zeros(self.shape, bool)
        for rows, cols in self.boxes:
            both[rows, cols] = True
        return [SimpleNamespace(mask=both) for _ in prompts]


def test_trials_are_also_seen_with_predicted_and_spread_masks(tmp_path):
    """Two touching boxes a scene: each trial with the true mask, the predictor's mask, and the two
    masks united, where the neighbour's successes count as failures for the prompted box."""
    pytest.importorskip("tifffile")
    from graspsam.training.grasp_outcome import collect_trials

    root = tmp_path / "data"
    boxes = [(slice(44, 84), slice(59, 69)), (slice(44, 84), slice(71, 81))]  # 2 px apart
    _write_two_box_scenes(root, boxes)
    cfg = GraspOutcomeConfig(cells=16, prompt_channel=True)
    plain = collect_trials(root, "all", cfg)
    assert plain.views == {"true": 2 * 2 * 3, "predicted": 0, "bleed": 0}
    every = collect_trials(root, "all", cfg, predictor=_SpreadingPredictor(boxes), bleed=True)
    # Per object: its 3 trials with the true and the predicted mask; spread: its 3 and the other's 2.
    assert every.views == {"true": 12, "predicted": 12, "bleed": 2 * 2 * (3 + 2)}
    assert len(every) == 12 + 12 + 20 and every.crops.shape[1] == 5
    # Per object: true (2 won, 1 failed), predicted (the same), spread (its own; the other's 2 fail).
    assert every.labels.tolist() == ([1, 1, 0] * 2 + [1, 1, 0, 0, 0]) * 4
    # The prompt channel holds the clicks.
    assert float(every.crops[:, 4].amax()) > 0.5
    again = collect_trials(root, "all", cfg, predictor=_SpreadingPredictor(boxes), bleed=True)
    assert torch.equal(every.crops, again.crops)  # seeded


def test_object_prompts_of_each_kind_and_their_mix(tmp_path):
    pytest.importorskip("tifffile")
    from graspsam.sim.evaluate import mask_prompt
    from graspsam.training.grasp_outcome import collect_trials

    mask = np.zeros((32, 32), bool)
    mask[5:9, 10:20] = True
    with pytest.raises(ValueError, match="mask is empty"):
        mask_prompt(np.zeros((32, 32), bool), "1point", np.random.default_rng(0))
    box = mask_prompt(mask, "box", np.random.default_rng(0))
    assert box.point_coords is None and box.box.tolist() == [10, 5, 20, 9]
    for kind, n in (("1point", 1), ("10points", 10)):
        p = mask_prompt(mask, kind, np.random.default_rng(0))
        assert p.box is None and p.point_coords.shape == (n, 2)
        cols, rows = np.floor(p.point_coords).astype(int).T
        assert mask[rows, cols].all()
        again = mask_prompt(mask, kind, np.random.default_rng(0))
        assert np.array_equal(p.point_coords, again.point_coords)

    root = tmp_path / "data"
    boxes = [(slice(44, 84), slice(59, 69)), (slice(44, 84), slice(71, 81))]
    _write_two_box_scenes(root, boxes, scenes=6)
    cfg = GraspOutcomeConfig(cells=16, prompt_channel=True)
    seen = _SpreadingPredictor(boxes)
    collect_trials(root, "all", cfg, prompts=["1point", "box"], predictor=seen)
    kinds = ["box" if p.box is not None else len(p.point_coords) for p in seen.prompts]
    assert len(kinds) == 12 and set(kinds) == {1, "box"}  # one drawn per object, both kinds drawn
    # With one kind, the clicks are those the single-kind default draws.
    ten, default = _SpreadingPredictor(boxes), _SpreadingPredictor(boxes)
    collect_trials(root, "all", cfg, prompts=["10points"], predictor=ten)
    collect_trials(root, "all", cfg, predictor=default)
    assert all(np.array_equal(a.point_coords, b.point_coords) for a, b in zip(ten.prompts, default.prompts))
    with pytest.raises(ValueError, match="unknown prompt kind"):
        collect_trials(root, "all", cfg, prompts=["three clicks"])


def test_predicted_masks_are_cut_at_depth_steps_as_the_reranker_cuts_them(tmp_path):
    """Two touching boxes 5 cm apart in height: the mask that spread over both is cut back to the
    clicked box for the predicted view (depth_step), or kept whole (depth_step=None)."""
    pytest.importorskip("tifffile")
    from graspsam.training.grasp_outcome import collect_trials

    root = tmp_path / "data"
    boxes = [(slice(44, 84), slice(50, 64)), (slice(44, 84), slice(64, 78))]  # touching
    _write_two_box_scenes(root, boxes, heights=(0.03, 0.08))
    cfg = GraspOutcomeConfig(cells=16)
    cut = collect_trials(root, "all", cfg, predictor=_SpreadingPredictor(boxes))
    whole = collect_trials(root, "all", cfg, predictor=_SpreadingPredictor(boxes), depth_step=None)
    # Each object: its 3 trials with the true mask, then with the predicted one. The cut keeps the
    # clicked box but its convex corner pixels, so the masks agree to within those.
    assert cut.views == whole.views == {"true": 12, "predicted": 12, "bleed": 0}
    for obj in range(4):
        true = cut.crops[6 * obj:6 * obj + 3, 1].float()
        predicted = cut.crops[6 * obj + 3:6 * obj + 6, 1].float()
        spread = whole.crops[6 * obj + 3:6 * obj + 6, 1].float()
        assert float((predicted - true).abs().mean()) < 0.2 * float((spread - true).abs().mean())


def test_roc_auc_matches_the_pairwise_definition():
    from graspsam.training.grasp_outcome import roc_auc

    rng = np.random.default_rng(1)
    scores = rng.integers(0, 5, 200).astype(float)  # many ties
    labels = rng.random(200) < 0.4
    pos, neg = scores[labels], scores[~labels]
    wins = (pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()
    pairwise = wins / (len(pos) * len(neg))
    assert roc_auc(scores, labels) == pytest.approx(pairwise)
    assert math.isnan(roc_auc(scores, np.ones(200, bool)))
