"""``postprocess="paper"``: the same grasps as the official evaluation's decoding, on the same maps.

The reference below is written from the official eval.py's description (notes: graspsam_spec.md §6):
nearest x4 upsampling of the 256 px maps to 1024 (``F.interpolate`` default), angle = atan2(sin, cos)
/ 2 after upsampling, width x 512, ``skimage.filters.gaussian`` with sigma 2 (quality), 2 (the angle
map itself) and 1 (width), then ``peak_local_max(min_distance=20, threshold_abs=0.2)``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn
from torch.nn import functional as F

from graspsam.inference.postprocess import POSTPROCESS_PRESETS, PostprocessConfig
from graspsam.inference.predictor import GraspPredictor
from graspsam.modeling.sam import Transform, make_transform

skimage = pytest.importorskip("skimage")


class MapsModel(nn.Module):
    """Returns fixed 256 x 256 maps for every prompt; a 1024 x 1024 image is its input, pixel for pixel."""

    img_size = 1024
    family = "efficient_sam"  # stretches to the input size: scale 1 for a 1024 x 1024 image
    width_scale = 512.0

    def __init__(self, maps: dict[str, torch.Tensor]) -> None:
        super().__init__()
        self.maps = maps
        self.weight = nn.Parameter(torch.zeros(1))

    def preprocess(self, image: np.ndarray) -> tuple[torch.Tensor, Transform]:
        return torch.zeros(1, 3, 1024, 1024), make_transform(self.family, 1024, image.shape[:2])

    def encode_image(self, images: torch.Tensor) -> torch.Tensor:
        return images

    def decode(self, features, point_coords=None, point_labels=None, boxes=None):
        p = (point_coords if boxes is None else boxes).shape[1]
        out = {k: v[None, None].expand(1, p, 256, 256) for k, v in self.maps.items()}
        return SimpleNamespace(mask=torch.zeros(1, p, 256, 256), **out)


def random_weight_like_maps(seed: int) -> dict[str, torch.Tensor]:
    """Maps with the texture of an untrained model's: blobs of quality with flat zero regions between
    them (ReLU), angles that wrap across ±90°, positive widths."""
    g = torch.Generator().manual_seed(seed)

    def field(sigma: float) -> torch.Tensor:
        x = torch.randn(1, 1, 256, 256, generator=g)
        k = torch.exp(-0.5 * (torch.arange(-8, 9.0) / sigma) ** 2)
        k = (k / k.sum())[None, None]
        x = F.conv2d(F.pad(x, (8, 8, 0, 0), mode="reflect"), k[..., None, :])
        x = F.conv2d(F.pad(x, (0, 0, 8, 8), mode="reflect"), k[..., :, None])
        return x[0, 0] / x.std()

    theta = math.pi / 2 * field(3.0)  # wraps: cos/sin of 2θ turn over several times
    return {
        "quality": (0.35 * field(2.0) + 0.1).clamp(min=0),
        "angle_cos": torch.cos(2 * theta),
        "angle_sin": torch.sin(2 * theta),
        "width": (0.1 + 0.03 * field(2.0)).clamp(min=0),
    }


def official_decoding(maps: dict[str, torch.Tensor], num_peaks: int) -> list[tuple[int, int, float, float]]:
    from skimage.feature import peak_local_max
    from skimage.filters import gaussian

    up = {k: F.interpolate(v[None, None], size=(1024, 1024))[0, 0] for k, v in maps.items()}
    q = up["quality"].numpy()
    ang = (torch.atan2(up["angle_sin"], up["angle_cos"]) / 2.0).numpy()
    width = up["width"].numpy() * 512
    q = gaussian(q, 2.0, preserve_range=True)
    ang = gaussian(ang, 2.0, preserve_range=True)
    width = gaussian(width, 1.0, preserve_range=True)
    peaks = peak_local_max(q, min_distance=20, threshold_abs=0.2, num_peaks=num_peaks)
    return [(int(r), int(c), float(ang[r, c]), float(width[r, c])) for r, c in peaks]


def _predict(maps: dict[str, torch.Tensor], postprocess, top_k: int):
    pred = GraspPredictor(MapsModel(maps), postprocess=postprocess)
    pred.set_image(np.zeros((1024, 1024, 3), np.uint8))
    return pred.predict_batch([{"point_coords": [[500, 500]]}, {"box": [100, 100, 900, 900]}], top_k=top_k)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_paper_postprocess_gives_the_official_grasps(seed: int) -> None:
    maps = random_weight_like_maps(seed)
    ref = official_decoding(maps, num_peaks=5)
    assert len(ref) == 5  # the maps have enough peaks for a top-5 comparison
    for res in _predict(maps, "paper", top_k=5):  # every prompt gets the same maps
        g = res.grasps
        assert len(g) == len(ref)
        for i, (row, col, angle, width) in enumerate(ref):
            assert tuple(g.center[i]) == (col, row)  # 0 px
            # The official angle is in the image's row-down frame; ours the same (x right, y down).
            assert math.degrees(abs(g.angle[i] - angle)) < 1e-3  # 0 deg, to float32 rounding
            assert g.width[i] == pytest.approx(width, rel=1e-5)
            assert g.jaw[i] == pytest.approx(width / 2, rel=1e-5)


def test_default_postprocess_differs_on_the_same_maps() -> None:
    # The reason the option exists: the default (map resolution, vector angle) picks other grasps.
    maps = random_weight_like_maps(0)
    ref = official_decoding(maps, num_peaks=5)
    g = _predict(maps, "default", top_k=5)[0].grasps
    same = len(g) == len(ref) and all(
        tuple(np.round(g.center[i])) == (c, r) and abs(g.angle[i] - a) < 1e-4
        for i, (r, c, a, _) in enumerate(ref)
    )
    assert not same


def test_presets_and_errors() -> None:
    assert PostprocessConfig.preset("paper") == PostprocessConfig(resolution="input", angle_smoothing="angle")
    assert PostprocessConfig.preset("default") == PostprocessConfig() == POSTPROCESS_PRESETS["default"]
    with pytest.raises(ValueError, match="unknown post-processing 'official'; choose from default, paper"):
        GraspPredictor(MapsModel(random_weight_like_maps(0)), postprocess="official")
    with pytest.raises(ValueError, match="angle_smoothing"):
        PostprocessConfig(angle_smoothing="cos")


def test_predict_and_eval_cli_paper_flag(tmp_path: Path) -> None:
    from PIL import Image

    from graspsam.apps.cli import build_parser, main
    from graspsam.apps.commands.predict import make_predictor

    image = tmp_path / "scene.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (60, 80, 3), dtype=np.uint8)).save(image)
    for name in ("default", "paper"):
        args = build_parser().parse_args(["predict", str(image), "--model", "graspsam_tiny_rein", "--point",
                                          "30,20", "--postprocess", name])
        assert make_predictor(args).postprocess_config == POSTPROCESS_PRESETS[name]
    out = tmp_path / "r.json"
    assert main(["predict", str(image), "--model", "graspsam_tiny_rein", "--point", "30,20", "--postprocess",
                 "paper", "--out", str(tmp_path / "out"), "--json", str(out)]) == 0
    assert json.loads(out.read_text())["results"][0]["prompt"]["kind"] == "points"
    with pytest.raises(SystemExit):  # argparse names the choices
        main(["predict", str(image), "--point", "30,20", "--postprocess", "official"])
    assert build_parser().parse_args(["eval", "--model", "m", "--data", "d", "--postprocess",
                                      "paper"]).postprocess == "paper"


def test_eval_builds_graspsam_with_the_paper_decoding() -> None:
    from graspsam.inference.detector_registry import build_detector

    det = build_detector("graspsam", model="graspsam_tiny_rein", postprocess="paper")
    assert det.predictor.postprocess_config == POSTPROCESS_PRESETS["paper"]
    oracle = build_detector("oracle", postprocess="paper")  # no maps: the option does not apply
    assert oracle.name
