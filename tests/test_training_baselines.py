"""GG-CNN and GR-ConvNet: published sizes, trainable with the engine, usable as two-stage detectors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from graspsam.modeling.baselines import GGCNN, GRConvNet
from graspsam.structures.grasps import Grasps
from graspsam.structures.prompts import Prompt
from graspsam.training.config import load_config
from graspsam.training.datamodule import GraspDataModule
from graspsam.training.engine import train


def _n(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def test_published_parameter_counts_and_shapes():
    assert _n(GGCNN(1)) == 62_420  # GG-CNN, depth input
    assert _n(GRConvNet(4, 32)) == 1_900_900  # GR-ConvNet RGB-D, arch.txt
    assert _n(GRConvNet(1, 32)) == 1_893_124
    assert _n(GRConvNet(4, 16)) == 479_156
    assert all(t.shape == (1, 1, 300, 300) for t in GGCNN(1)(torch.zeros(1, 1, 300, 300)))
    assert all(t.shape == (1, 1, 224, 224) for t in GRConvNet(4)(torch.zeros(1, 4, 224, 224)))


def _samples(n: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        img = rng.integers(0, 60, (80, 80, 3), dtype=np.uint8)
        x, y = (int(v) for v in rng.integers(24, 56, 2))
        m = np.zeros((80, 80), bool)
        m[y - 12 : y + 12, x - 12 : x + 12] = True
        img[m] = 220
        out.append(
            {
                "image": img,
                "mask": m,
                "grasps": Grasps([[x, y]], 0.4, 30.0, 10.0, 1.0),
                "depth": None,
                "key": str(i),
                "split": "base",
                "text": None,
            }
        )
    return out


@pytest.mark.parametrize(
    "arch, precision",
    [("ggcnn", "32"), ("ggcnn", "bf16-mixed"), pytest.param("grconvnet", "32", marks=pytest.mark.slow)],
)
def test_baseline_trains_and_runs_two_stage(arch, precision, tmp_path):
    """Also in ``bf16-mixed`` (the bundled recipe's, for the CPU's bfloat16 matrix units): the loss still
    falls and the export holds the float32 master weights, so inference runs in float32."""
    cfg = load_config(
        None,
        [
            f"arch={arch}",
            "model.baseline_input_size=48",
            "model.baseline_channels=8",
            f"output_dir={tmp_path / 'run'}",
            "epochs=5",
            "batch_size=4",
            "lr=1e-3",
            "trainer.loggers=[csv]",
            "trainer.progress_bar=false",
            "trainer.accelerator=cpu",
            "trainer.checkpoint_every_n_steps=0",
            f"trainer.precision={precision}",
        ],
    )
    from safetensors import safe_open

    from graspsam.training.datamodule import collate_batch, default_transform
    from graspsam.training.module import GraspModule, build_model

    torch.manual_seed(0)
    model = build_model(cfg.model)
    tf = default_transform(cfg)
    train_set = _samples(8, 0)
    batch = collate_batch([tf(s) for s in train_set])

    def loss() -> float:
        m = GraspModule(cfg, model).eval()
        with torch.no_grad():
            return float(m.criterion(m(batch), batch).total)

    before = loss()
    res = train(cfg, model=model, datamodule=GraspDataModule(cfg, train_set, _samples(4, 1)))
    assert res.global_step == 10
    assert loss() < before
    with safe_open(str(tmp_path / "run" / "export" / "model.safetensors"), "pt") as f:
        dtypes = {t.dtype for t in map(f.get_tensor, f.keys()) if t.is_floating_point()}
    assert dtypes == {torch.float32}

    from graspsam.inference.baselines import TwoStageDetector
    from graspsam.inference.detector_registry import build_detector
    from graspsam.modeling.backbones import build_sam

    sam = build_sam("efficient_sam_tiny")
    det = build_detector(arch, checkpoint=str(tmp_path / "run" / "export"), sam=sam)
    assert isinstance(det, TwoStageDetector) and det.input_size == 48
    s = _samples(1, 5)[0]
    pred = det.predict(s["image"], [Prompt(box=np.array([10, 10, 60, 60]))], top_k=3)
    assert len(pred) == 1 and pred[0].mask.shape == (80, 80) and len(pred[0].grasps) <= 3
    # The same folder is found by path alone (the checkpoint loader used by `graspsam eval --model DIR`).
    det2 = build_detector(str(tmp_path / "run" / "export"), sam=sam)
    assert det2.arch == arch
    det_tta = build_detector(str(tmp_path / "run" / "export"), sam=sam, tta=True)
    assert det_tta.tta and len(det_tta.predict(s["image"], [Prompt(box=np.array([10, 10, 60, 60]))])) == 1
    # `graspsam eval --postprocess paper`: the baselines smooth the angle map itself, as GG-CNN's code.
    paper = build_detector(str(tmp_path / "run" / "export"), sam=sam, postprocess="paper")
    assert paper.decode_kwargs == {"angle_smoothing": "angle"} and det2.decode_kwargs == {}
    assert len(paper.predict(s["image"], [Prompt(box=np.array([10, 10, 60, 60]))], top_k=3)[0].grasps) <= 3
    with pytest.raises(ValueError, match="unknown post-processing 'fast'"):
        build_detector(str(tmp_path / "run" / "export"), sam=sam, postprocess="fast")


@pytest.mark.parametrize("arch, size", [("ggcnn", 60), ("grconvnet", 48)])
def test_baseline_tta_maps_turn_with_the_input(arch, size):
    """Averaged over the 8 symmetries, the maps of a turned (or mirrored) input are the turned maps:
    quality and opening move, and the grasp angle turns with the image (cos 2θ, sin 2θ change sign as
    ``undo_dihedral_maps`` says). A plain network is not equivariant, so the check can fail."""
    from graspsam.inference.baselines import TwoStageDetector
    from graspsam.modeling.baselines import BaselineGraspModel
    from graspsam.structures.dihedral import apply_dihedral

    torch.manual_seed(0)
    net = BaselineGraspModel(arch, 3, size, channels=8, dropout=0.0)
    x = torch.randn(1, 3, size, size)
    plain = TwoStageDetector(net, arch, size, "rgb", sam=None)
    tta = TwoStageDetector(net, arch, size, "rgb", sam=None, tta=True)
    for d, (cos_sign, sin_sign) in ((1, (-1, -1)), (2, (1, 1)), (4, (1, -1)), (5, (-1, 1))):
        want, got = tta.grasp_maps(x), tta.grasp_maps(apply_dihedral(x, d))
        signs = {"quality": 1, "width": 1, "angle_cos": cos_sign, "angle_sin": sin_sign}
        for name, sign in signs.items():
            torch.testing.assert_close(got[name], sign * apply_dihedral(want[name], d), rtol=1e-4, atol=1e-5)
    raw, raw_turned = plain.grasp_maps(x), plain.grasp_maps(apply_dihedral(x, 1))
    assert (raw_turned["quality"] - apply_dihedral(raw["quality"], 1)).abs().max() > 1e-3


@pytest.mark.parametrize("arch, size", [("ggcnn", 60), ("grconvnet", 48)])
def test_channels_last_run_gives_the_plain_layout_results(arch, size):
    from graspsam.modeling.baselines import BaselineGraspModel

    torch.manual_seed(0)
    model = BaselineGraspModel(arch, 3, size, channels=8, dropout=0.0).eval()
    x = torch.randn(2, 3, size, size, requires_grad=True)
    out = model(x)  # the wrapper runs the network on a channels-last copy on CPU
    with torch.no_grad():
        plain = model.net(x.contiguous())
    for got, ref in zip((out.quality, out.angle_cos, out.angle_sin, out.width), plain, strict=True):
        torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)
    out.quality.sum().backward()  # gradients reach the caller's NCHW input
    assert x.grad is not None and x.grad.shape == x.shape and x.grad.abs().max() > 0

