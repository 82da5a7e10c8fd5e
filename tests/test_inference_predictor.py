"""GraspPredictor: every prompt type, coordinate mapping, batching, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from graspsam.inference.loading import ModelNotFoundError, load_model
from graspsam.inference.predictor import GraspPredictor, NoImageError
from graspsam.structures.grasps import Grasps, wrap_angle
from graspsam.structures.prompts import Prompt, PromptError
from inference_standin import ANGLE, OPENING, StandInGraspSAM


def _image(h: int = 100, w: int = 200, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def tiny_model() -> torch.nn.Module:
    from graspsam.modeling.registry import build_graspsam

    torch.manual_seed(0)
    return build_graspsam("graspsam_tiny_rein").eval()


@pytest.mark.parametrize("family", ["mobile_sam", "efficient_sam"])
def test_point_prompt_maps_back_to_original_pixels(family: str) -> None:
    # The stand-in puts its grasp peak at the prompt (model pixels); the predictor must return it at
    # the prompt in original pixels, within one map cell (4 model px -> 4 / scale original px).
    pred = GraspPredictor(StandInGraspSAM(family=family))
    pred.set_image(_image())
    sx, sy = pred.image_state.scale
    for x, y in [(120.0, 40.0), (60.0, 70.0)]:
        res = pred.predict(point_coords=[[x, y]], point_labels=[1], top_k=3)
        assert len(res.grasps) == 1  # one peak in the stand-in's maps
        cx, cy = res.grasps.center[0]
        assert abs(cx - x) <= 4 / sx and abs(cy - y) <= 4 / sy
        assert res.mask.shape == (100, 200) and res.mask[int(y), int(x)]
        # Geometry: opening OPENING model px along ANGLE, stretched back by the input scale.
        expected = Grasps([[0, 0]], ANGLE, OPENING, OPENING / 2, 1.0).scaled(1 / sx, 1 / sy)
        assert res.grasps.width[0] == pytest.approx(expected.width[0], rel=1e-5)
        assert float(wrap_angle(res.grasps.angle[0] - expected.angle[0])) == pytest.approx(0, abs=1e-5)
        assert set(res.timings) >= {"preprocess", "encode", "decode", "postprocess"}


def test_box_and_mixed_prompts() -> None:
    pred = GraspPredictor(StandInGraspSAM())
    pred.set_image(_image())
    res = pred.predict(box=[20, 20, 60, 80])
    assert np.abs(res.grasps.center[0] - [40, 50]).max() <= 4 / pred.image_state.scale[0]
    assert res.prompt.kind == "box"
    mixed = pred.predict(point_coords=[[150, 50]], point_labels=[1], box=[20, 20, 60, 80])
    assert mixed.prompt.kind == "mixed"


def test_bgr_is_converted() -> None:
    img = _image()
    a, b = GraspPredictor(StandInGraspSAM()), GraspPredictor(StandInGraspSAM())
    a.set_image(img)
    b.set_image(np.ascontiguousarray(img[..., ::-1]), image_format="BGR")
    assert np.array_equal(a.image_state.image, b.image_state.image)


def test_batch_is_one_decoder_call_and_matches_single(tiny_model: torch.nn.Module) -> None:
    pred = GraspPredictor(tiny_model, decoder_batch_size=None)
    pred.set_image(_image(120, 160))
    prompts = [
        Prompt(point_coords=[[50, 60], [10, 10]], point_labels=[1, 0]),
        {"box": [10, 10, 90, 100]},
        {"point_coords": [[140, 20], [100, 90]], "point_labels": [1, 1]},
    ]
    batch = pred.predict_batch(prompts, top_k=3)
    assert [r.prompt.kind for r in batch] == ["points", "box", "points"]  # input order kept
    for p, r in zip(prompts[::2], batch[::2]):
        single = pred.predict(prompt=p if isinstance(p, Prompt) else Prompt(**p), top_k=3)
        assert np.array_equal(single.mask, r.mask)
        np.testing.assert_allclose(single.maps["quality"], r.maps["quality"], atol=1e-5)
        np.testing.assert_allclose(single.grasps.center, r.grasps.center, atol=1e-6)


def test_decoder_calls_are_grouped_by_box() -> None:
    model = StandInGraspSAM()
    pred = GraspPredictor(model, decoder_batch_size=None)
    pred.set_image(_image())
    pred.predict_batch(
        [
            {"box": [0, 0, 10, 10]},
            {"point_coords": [[5, 5]]},
            {"box": [5, 5, 30, 30]},
            {"point_coords": [[50, 50]]},
            {"point_coords": [[50, 50], [60, 60]]},
        ]
    )
    # One call per prompt shape (box / 1 point / 2 points), never one per prompt.
    assert sorted(model.decode_calls) == [1, 2, 2]
    model.decode_calls.clear()
    pred.predict_batch([{"point_coords": [[10 + i, 20]]} for i in range(10)])
    assert model.decode_calls == [10]
    model.decode_calls.clear()
    chunked = GraspPredictor(model, decoder_batch_size=4)
    chunked.set_image(_image())
    res = chunked.predict_batch([{"point_coords": [[10 + 10 * i, 20]]} for i in range(10)])
    assert model.decode_calls == [4, 4, 2]
    assert [round(r.prompt.point_coords[0, 0]) for r in res] == [10 + 10 * i for i in range(10)]
    # The default on a CPU: chunks of CPU_DECODER_BATCH_SIZE prompts.
    from graspsam.inference.predictor import CPU_DECODER_BATCH_SIZE

    model.decode_calls.clear()
    auto = GraspPredictor(model)
    assert auto.decoder_batch_size == CPU_DECODER_BATCH_SIZE
    auto.set_image(_image())
    auto.predict_batch([{"point_coords": [[10 + i, 20]]} for i in range(3)])
    assert sum(model.decode_calls) == 3 and max(model.decode_calls) == CPU_DECODER_BATCH_SIZE
    for bad in (0, "all", True):
        with pytest.raises(ValueError, match="decoder_batch_size"):
            GraspPredictor(model, decoder_batch_size=bad)


def test_encode_runs_once_per_image(tiny_model: torch.nn.Module) -> None:
    calls = []
    original = tiny_model.encode_image

    def counting(x: torch.Tensor):
        calls.append(1)
        return original(x)

    tiny_model.encode_image = counting
    try:
        pred = GraspPredictor(tiny_model)
        pred.set_image(_image(64, 64))
        for i in range(3):
            pred.predict(point_coords=[[10 + i, 10]])
        assert len(calls) == 1
    finally:
        del tiny_model.encode_image


def test_image_state_swap(tiny_model: torch.nn.Module) -> None:
    pred = GraspPredictor(tiny_model)
    pred.set_image(_image(64, 80, seed=1))
    first = pred.image_state
    r1 = pred.predict(point_coords=[[30, 30]])
    pred.set_image(_image(64, 80, seed=2))
    pred.set_image_state(first)
    r2 = pred.predict(point_coords=[[30, 30]])
    assert np.array_equal(r1.mask, r2.mask)


def test_bfloat16_precision_runs(tiny_model: torch.nn.Module) -> None:
    ref, bf = GraspPredictor(tiny_model), GraspPredictor(tiny_model, precision="bfloat16")
    img = _image(64, 64)
    ref.set_image(img)
    bf.set_image(img)
    a, b = ref.predict(point_coords=[[30, 30]]), bf.predict(point_coords=[[30, 30]])
    assert b.maps["quality"].dtype == np.float32
    assert np.abs(a.maps["quality"] - b.maps["quality"]).max() < 0.25  # close, not bit-equal


def test_bfloat16_falls_back_to_float32_where_it_would_be_emulated(
    tiny_model: torch.nn.Module, monkeypatch
) -> None:
    from graspsam.inference.detector_registry import build_detector
    from graspsam.modeling import fused_ops

    monkeypatch.setattr(fused_ops, "cpu_bf16_supported", lambda: False)
    with pytest.warns(RuntimeWarning, match="no bfloat16 units"):
        pred = GraspPredictor(tiny_model, precision="bfloat16")
    assert pred.precision == "float32"
    # graspsam eval / the server build their predictors the same way.
    with pytest.warns(RuntimeWarning, match="running in float32"):
        det = build_detector("graspsam", model="graspsam_tiny_rein", precision="bfloat16")
    assert det.predictor.precision == "float32"
    monkeypatch.setattr(fused_ops, "cpu_bf16_supported", lambda: True)
    assert GraspPredictor(tiny_model, precision="bfloat16").precision == "bfloat16"


@pytest.mark.parametrize(
    ("image", "message"),
    [
        (np.zeros((10, 10), np.uint16), "single-channel"),
        (np.zeros((10, 10, 4), np.uint8), "4 channels"),
        (np.zeros((10, 10, 3), np.float32), "dtype is float32"),
        ([[1, 2, 3]], "numpy array"),
        (torch.zeros(10, 10, 3, dtype=torch.uint8), "torch tensor"),
        (np.zeros((1, 10, 3), np.uint8), "too small"),
    ],
)
def test_bad_images(image: object, message: str) -> None:
    pred = GraspPredictor(StandInGraspSAM())
    with pytest.raises((ValueError, TypeError), match=message):
        pred.set_image(image)


def test_image_from_a_path_or_pil(tmp_path) -> None:
    from PIL import Image

    rgb = _image()
    ref = GraspPredictor(StandInGraspSAM())
    ref.set_image(rgb)
    want = ref.predict(point_coords=[[120, 40]]).grasps
    Image.fromarray(np.dstack([rgb, np.full(rgb.shape[:2], 255, np.uint8)]), "RGBA").save(tmp_path / "x.png")
    for image in (tmp_path / "x.png", str(tmp_path / "x.png"), Image.open(tmp_path / "x.png")):
        pred = GraspPredictor(StandInGraspSAM())
        pred.set_image(image)
        np.testing.assert_allclose(pred.predict(point_coords=[[120, 40]]).grasps.center, want.center)
    with pytest.raises(FileNotFoundError, match=r"missing\.png does not exist"):
        ref.set_image(tmp_path / "missing.png")
    (tmp_path / "notes.png").write_text("not an image")
    with pytest.raises(ValueError, match="not a readable image"):
        ref.set_image(tmp_path / "notes.png")
    with pytest.raises(ValueError, match="applies to arrays"):
        ref.set_image(tmp_path / "x.png", image_format="BGR")
    with pytest.raises(ValueError, match=r"PIL image has mode 'I;16' \(1 channel\)"):
        ref.set_image(Image.fromarray(rgb[..., 0].astype(np.uint16)))


def test_grey_images_are_replicated_into_rgb(tmp_path) -> None:
    from PIL import Image

    grey = _image()[..., 1].copy()
    ref = GraspPredictor(StandInGraspSAM())
    ref.set_image(np.repeat(grey[..., None], 3, axis=2))
    want = ref.predict(point_coords=[[120, 40]])
    Image.fromarray(grey).save(tmp_path / "grey.png")
    Image.fromarray(np.dstack([grey, np.full(grey.shape, 255, np.uint8)]), "LA").save(tmp_path / "grey_a.png")
    files = (tmp_path / "grey.png", tmp_path / "grey_a.png")
    for image in (grey, grey[..., None], Image.fromarray(grey), *files):
        pred = GraspPredictor(StandInGraspSAM())
        pred.set_image(image)
        assert pred.image_state.image.shape == (*grey.shape, 3)
        got = pred.predict(point_coords=[[120, 40]])
        np.testing.assert_array_equal(got.mask, want.mask)
        np.testing.assert_allclose(got.grasps.center, want.grasps.center)


def test_bad_image_format_and_depth() -> None:
    pred = GraspPredictor(StandInGraspSAM())
    with pytest.raises(ValueError, match="image_format"):
        pred.set_image(_image(), image_format="RGBA")
    with pytest.raises(ValueError, match="depth shape"):
        pred.set_image(_image(), depth=np.zeros((5, 5), np.float32))


def test_prompt_errors() -> None:
    pred = GraspPredictor(StandInGraspSAM())
    with pytest.raises(NoImageError, match="set_image"):
        pred.predict(point_coords=[[1, 1]])
    pred.set_image(_image())
    with pytest.raises(PromptError, match="no prompt"):
        pred.predict()
    with pytest.raises(PromptError, match="outside the 200x100 image"):
        pred.predict(point_coords=[[250, 10]])
    with pytest.raises(PromptError, match="outside"):
        pred.predict(box=[-5, 0, 10, 10])
    with pytest.raises(PromptError, match="shape"):
        pred.predict(point_coords=[[1, 2, 3]])
    with pytest.raises(PromptError, match="point_labels"):
        pred.predict(point_coords=[[1, 2]], point_labels=[2])
    with pytest.raises(PromptError, match=r"invalid prompt|could not convert"):
        pred.predict(point_coords=[["a", "b"]])
    with pytest.raises(PromptError, match="prompt 1"):
        pred.predict_batch([{"point_coords": [[1, 1]]}, {"point_coords": [[500, 1]]}])
    with pytest.raises(PromptError, match="unknown prompt keys"):
        pred.predict_batch([{"points": [[1, 1]]}])
    with pytest.raises(PromptError, match="no prompt"):
        pred.predict_batch([])
    with pytest.raises(ValueError, match="top_k"):
        pred.predict(point_coords=[[1, 1]], top_k=0)


def test_model_errors() -> None:
    with pytest.raises(TypeError, match="GraspSAM-like"):
        GraspPredictor(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="precision"):
        GraspPredictor(StandInGraspSAM(), precision="fp8")
    with pytest.raises(ModelNotFoundError, match="unknown model 'nope'"):
        load_model("nope")
    with pytest.raises(ModelNotFoundError, match="does not exist"):
        load_model("missing/dir/model.safetensors")


def test_from_pretrained_checkpoint(tmp_path, tiny_model: torch.nn.Module) -> None:
    from graspsam.modeling.serialization import save_graspsam

    save_graspsam(tiny_model, tmp_path / "ckpt", self_contained=True)
    pred = GraspPredictor.from_pretrained(tmp_path / "ckpt")
    ref = GraspPredictor(tiny_model)
    img = _image(64, 64)
    pred.set_image(img)
    ref.set_image(img)
    np.testing.assert_allclose(
        pred.predict(point_coords=[[20, 20]]).maps["quality"],
        ref.predict(point_coords=[[20, 20]]).maps["quality"],
        atol=1e-6,
    )


def test_encode_once_batched_path_equals_plain_forward(tiny_model: torch.nn.Module) -> None:
    # The predictor's speed-ups (encode once, prompt-independent features reused, batched prompts)
    # must not change the numbers: compare with one un-batched model.forward per prompt.
    img = _image(96, 128, seed=3)
    pred = GraspPredictor(tiny_model)
    pred.set_image(img)
    pts = [[[30.0, 40.0], [90.0, 20.0]], [[100.0, 70.0], [10.0, 10.0]]]
    results = pred.predict_batch([{"point_coords": p, "point_labels": [1, 0]} for p in pts])
    x, transform = tiny_model.preprocess(img)
    sx, sy = transform.scale_xy
    for p, res in zip(pts, results):
        coords = (torch.tensor(p) + 0.5) * torch.tensor([sx, sy]) - 0.5
        with torch.inference_mode():
            out = tiny_model(x, coords[None, None], torch.tensor([[[1, 0]]]))
        h, w = res.maps["quality"].shape
        np.testing.assert_allclose(res.maps["quality"], out.quality[0, 0, :h, :w].numpy(), atol=1e-4)


def test_postprocess_at_input_resolution_agrees() -> None:
    from graspsam.inference.postprocess import PostprocessConfig

    img = _image()
    fast = GraspPredictor(StandInGraspSAM(img_size=256))
    slow = GraspPredictor(StandInGraspSAM(img_size=256), postprocess=PostprocessConfig(resolution="input"))
    for p in (fast, slow):
        p.set_image(img)
    a = fast.predict(point_coords=[[120, 40]])
    b = slow.predict(point_coords=[[120, 40]])
    assert np.abs(a.grasps.center[0] - b.grasps.center[0]).max() <= 4 / fast.image_state.scale[0]
    assert a.grasps.angle[0] == pytest.approx(b.grasps.angle[0], abs=1e-3)
    with pytest.raises(ValueError, match="resolution"):
        PostprocessConfig(resolution="full")


def test_postprocess_settings_from_a_mapping() -> None:
    img = _image()
    plain = GraspPredictor(StandInGraspSAM(img_size=256))
    strict = GraspPredictor(StandInGraspSAM(img_size=256),
                           postprocess={"threshold": 0.999, "min_distance": 8})
    assert strict.postprocess_config.threshold == 0.999 and strict.postprocess_config.min_distance == 8
    for p in (plain, strict):
        p.set_image(img)
    # Nothing of the stand-in's map reaches 0.999: the threshold took effect.
    assert len(plain.predict(point_coords=[[120, 40]]).grasps) > 0
    assert len(strict.predict(point_coords=[[120, 40]]).grasps) == 0
    with pytest.raises(ValueError, match=r"unknown post-processing setting\(s\) \['sigma'\]"):
        GraspPredictor(StandInGraspSAM(img_size=256), postprocess={"sigma": 1.0})


def test_object_zoom_refines_on_a_crop_around_the_first_mask() -> None:
    from graspsam.inference.results import GraspResult

    img = _image(100, 200)
    plain = GraspPredictor(StandInGraspSAM())
    zoomed = GraspPredictor(StandInGraspSAM(), zoom=2.0)
    for pred in (plain, zoomed):
        pred.set_image(img)
    x, y = 120.0, 40.0
    a = plain.predict(point_coords=[[x, y]], top_k=1)
    b = zoomed.predict(point_coords=[[x, y]], top_k=1)
    assert a.zoom_box is None and "zoom" not in a.timings
    # First pass: a disc of radius 8 model px = 25 original px; the crop is a square twice its box
    # (~100 px, under the image's 100-px short side), containing the prompt.
    x0, y0, x1, y1 = b.zoom_box
    side = x1 - x0
    assert y1 - y0 == side and 90 <= side <= 100 and x0 <= x < x1 and y0 <= y < y1
    per_px = side / 64  # original px per model px on the crop, against 200 / 64 on the whole image
    assert np.abs(b.grasps.center[0] - [x, y]).max() <= 4 * per_px
    # The stand-in's opening is 12 model px: 37.5 original px on the whole image, 12 * per_px here.
    assert a.grasps.width[0] == pytest.approx(12 / plain.image_state.scale[0], rel=1e-5)
    assert b.grasps.width[0] == pytest.approx(12 * per_px, rel=1e-5)
    assert b.mask.shape == (100, 200) and b.mask[int(y), int(x)] and not b.mask[:, :x0].any()
    assert b.timings["zoom"] > 0
    q = b.map_at_image_size("quality")
    assert q.shape == (100, 200) and q[int(y), int(x)] > 0.5 and not q[:, :x0].any()
    back = GraspResult.from_json(b.to_json(include_maps=True))
    assert back.zoom_box == b.zoom_box and np.array_equal(back.map_at_image_size("quality"), q)
    # zoom=0 switches it off; a crop that is the whole image is skipped.
    assert GraspPredictor(StandInGraspSAM(), zoom=0).zoom == 0
    whole = GraspPredictor(StandInGraspSAM(), zoom=50.0)
    whole.set_image(_image(100, 100))
    assert whole.predict(point_coords=[[50, 40]]).zoom_box is None
    with pytest.raises(ValueError, match="zoom"):
        GraspPredictor(StandInGraspSAM(), zoom=0.5)


def test_zoom_is_off_unless_asked_and_its_min_side_is_the_predictors() -> None:
    from graspsam.modeling.registry import build_graspsam

    pred = GraspPredictor(build_graspsam("graspsam_tiny_none"))
    assert (pred.zoom, pred.zoom_min_side) == (0, 64)
    assert GraspPredictor(StandInGraspSAM(), zoom=None).zoom == 0
    sides = []
    for min_side in (1, 90):
        zoomed = GraspPredictor(StandInGraspSAM(), zoom=1.0, zoom_min_side=min_side)
        zoomed.set_image(_image(100, 200))
        x0, _, x1, _ = zoomed.predict(point_coords=[[120.0, 40.0]], top_k=1).zoom_box
        sides.append(x1 - x0)
    # The first-pass disc's box is ~50 px: zoom 1 keeps that side unless the minimum is larger.
    assert sides[0] < 90 and sides[1] == 90
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="zoom_min_side"):
            GraspPredictor(StandInGraspSAM(), zoom=2.0, zoom_min_side=bad)


def test_zoom_max_side_zooms_only_objects_small_in_the_image() -> None:
    """The first-pass disc's box is ~50 px of the 200-px image's longer side (0.25): zoomed under a
    limit above that, answered on the whole image under one below it, exactly as without the zoom."""
    img, click = _image(100, 200), [[120.0, 40.0]]
    answers = {}
    for name, kwargs in {"plain": {}, "zoom": {"zoom": 2.0}, "above": {"zoom": 2.0, "zoom_max_side": 0.3},
                         "below": {"zoom": 2.0, "zoom_max_side": 0.2}}.items():
        pred = GraspPredictor(StandInGraspSAM(), **kwargs)
        pred.set_image(img)
        answers[name] = pred.predict(point_coords=click, top_k=1)
    assert answers["zoom"].zoom_box is not None and answers["above"].zoom_box == answers["zoom"].zoom_box
    assert np.array_equal(answers["above"].grasps.center, answers["zoom"].grasps.center)
    assert answers["below"].zoom_box is None and "zoom" not in answers["below"].timings
    assert np.array_equal(answers["below"].grasps.center, answers["plain"].grasps.center)
    assert np.array_equal(answers["below"].mask, answers["plain"].mask)
    for bad in (0, 1.5, -0.1, True):
        with pytest.raises(ValueError, match="zoom_max_side"):
            GraspPredictor(StandInGraspSAM(), zoom=2.0, zoom_max_side=bad)
    with pytest.raises(ValueError, match="give zoom"):
        GraspPredictor(StandInGraspSAM(), zoom_max_side=0.2)
