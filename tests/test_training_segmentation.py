"""Stage-1 promptable segmentation pretraining: prompts, loss, and that a tiny SAM learns."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from graspsam.modeling.backbones import build_sam
from graspsam.training.segmentation import (
    PretrainConfig,
    SegmentationSamples,
    pretrain,
    recalibrate_batchnorm,
    sample_prompts,
    save_sam,
    segmentation_loss,
)


def _square_masks(b: int, s: int) -> torch.Tensor:
    m = torch.zeros(b, s, s)
    m[:, s // 4 : s // 2, s // 4 : 3 * s // 4] = 1
    return m


def test_sampled_prompts_lie_in_the_mask():
    masks = _square_masks(3, 64)
    g = torch.Generator().manual_seed(0)
    (coords, labels), boxes = sample_prompts(masks, g, "5point")
    assert boxes is None and coords.shape == (3, 5, 2) and labels.eq(1).all()
    xs, ys = coords[..., 0].long(), coords[..., 1].long()
    assert masks[0, ys[0], xs[0]].eq(1).all()
    points, boxes = sample_prompts(masks, g, "box")
    assert points is None and boxes[0].tolist() == [16, 16, 47, 31]


def test_loss_is_finite_on_empty_target_and_low_for_a_perfect_prediction():
    target = _square_masks(1, 16)[:, None]
    perfect = (target * 2 - 1) * 20
    loss_good, parts = segmentation_loss(perfect, torch.ones(1, 1), target)
    loss_bad, _ = segmentation_loss(-perfect, torch.ones(1, 1), target)
    assert loss_good < 0.05 < loss_bad and parts["iou"] == 1
    empty, _ = segmentation_loss(perfect, torch.zeros(1, 1), torch.zeros_like(target))
    assert torch.isfinite(empty)


def test_tiny_sam_learns_to_segment_and_saves_loadable_weights(tmp_path):
    torch.manual_seed(0)
    sam = build_sam("mobile_sam_tiny")
    s = sam.img_size
    images = torch.randn(2, 3, s, s)
    masks = _square_masks(2, s)
    images[:, :, s // 4 : s // 2, s // 4 : 3 * s // 4] += 2.0  # the object is visible in the image
    low = torch.nn.functional.interpolate(masks[:, None], scale_factor=0.25)[:, 0]
    opt = torch.optim.AdamW(sam.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(25):
        points, _ = sample_prompts(masks, g, "3point")
        logits, iou = sam(images, points=points)
        loss, _ = segmentation_loss(logits, iou, low)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]
    path = save_sam(sam, tmp_path / "sam.safetensors")
    again = build_sam("mobile_sam_tiny", checkpoint=path)
    for (k, a), b in zip(sam.state_dict().items(), again.state_dict().values()):
        assert torch.equal(a, b), k


def test_prompt_modes_are_checked_and_an_empty_mask_still_gives_a_prompt():
    g = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match="2point"):
        sample_prompts(_square_masks(1, 16), g, "2point")
    masks = torch.cat([_square_masks(1, 16), torch.zeros(1, 16, 16)])
    (coords, _), _ = sample_prompts(masks, g, "3point")
    assert coords[1].eq(8).all()  # the image centre for the fully occluded object
    _, boxes = sample_prompts(masks, g, "box")
    assert boxes[1].tolist() == [8, 8, 8, 8]


def _write_jacquard(root, n: int = 4, size: int = 64) -> None:
    """``n`` single-object scenes in the Jacquard layout: a bright square on a dark table."""
    rng = np.random.default_rng(0)
    for i in range(n):
        obj = f"ob{i}"
        d = root / obj
        d.mkdir(parents=True)
        x0, y0 = rng.integers(8, size - 28, 2)
        mask = np.zeros((size, size), np.uint8)
        mask[y0 : y0 + 20, x0 : x0 + 20] = 255
        rgb = np.full((size, size, 3), 30, np.uint8)
        rgb[mask > 0] = (220, 60, 40)
        Image.fromarray(rgb).save(d / f"0_{obj}_RGB.png")
        Image.fromarray(mask).save(d / f"0_{obj}_mask.png")
        (d / f"0_{obj}_grasps.txt").write_text(f"{x0 + 10};{y0 + 10};0.0;24.0;8.0\n")
    (root / "splits").mkdir()
    (root / "splits" / "seen.txt").write_text("\n".join(f"0_ob{i}" for i in range(n)) + "\n")
    (root / "splits" / "unseen.txt").write_text("")


def test_segmentation_samples_match_the_decoder_grid(tmp_path):
    from graspsam.data import build_dataset

    _write_jacquard(tmp_path)
    items = SegmentationSamples(build_dataset("jacquard", tmp_path, split="all"), 32)
    item = items[0]
    assert item["image"].shape == (3, 32, 32) and item["mask"].shape == (32, 32)
    low = item["mask_lowres"]
    assert low.shape == (8, 8) and 0 < low.sum() < 64
    pooled = item["mask"].reshape(8, 4, 8, 4).mean((1, 3)) >= 0.5
    assert torch.equal(low.bool(), pooled)
    with pytest.raises(ValueError, match="multiple of 4"):
        SegmentationSamples(items.dataset, 30)


def test_pretrain_config_names_bad_keys():
    with pytest.raises(ValueError, match="lerning_rate"):
        PretrainConfig.from_dict({"datasets": ["jacquard:x"], "lerning_rate": 1})
    with pytest.raises(ValueError, match="datasets"):
        PretrainConfig.from_dict({})
    with pytest.raises(ValueError, match="max_steps"):
        PretrainConfig.from_dict({"datasets": ["jacquard:x"], "max_steps": 0})


def test_pretrain_runs_end_to_end_and_writes_a_loadable_sam(tmp_path):
    _write_jacquard(tmp_path / "data")
    config = PretrainConfig(
        datasets=[f"jacquard:{tmp_path / 'data'}"], backbone="mobile_sam_tiny", batch_size=2, epochs=1,
        output_dir=str(tmp_path / "run"), lr=1e-3,
    )
    metrics = pretrain(config)
    assert metrics["train_samples"] == 2 and metrics["val_samples"] == 1 and metrics["global_step"] == 1
    assert set(metrics["val_miou"]) == {"1point", "10points", "box"}
    assert all(0.0 <= v <= 1.0 for v in metrics["val_miou"].values())
    sam = build_sam("mobile_sam_tiny", checkpoint=tmp_path / "run" / "sam.safetensors")
    assert (tmp_path / "run" / "metrics.json").is_file() and sam.img_size == 128


def test_batchnorm_recalibration_gives_the_data_statistics():
    sam = build_sam("mobile_sam_tiny")
    s = sam.img_size
    data = [{"image": torch.randn(3, s, s) * 2 + 1} for _ in range(4)]
    conv, bn = sam.image_encoder.patch_embed.seq[0].c, sam.image_encoder.patch_embed.seq[0].bn
    bn.running_mean.fill_(123.0)
    assert recalibrate_batchnorm(sam, data, batch_size=2) == 2
    with torch.no_grad():
        expected = conv(torch.stack([d["image"] for d in data])).mean((0, 2, 3))
    torch.testing.assert_close(bn.running_mean, expected, rtol=1e-4, atol=1e-4)
    assert not sam.training and bn.momentum == 0.1


def test_augmented_samples_keep_image_and_mask_aligned_and_are_reproducible(tmp_path):
    from graspsam.data import build_dataset

    _write_jacquard(tmp_path)
    data = build_dataset("jacquard", tmp_path, split="all")
    a = SegmentationSamples(data, 64, augment=True, seed=3, cache=True)
    b = SegmentationSamples(data, 64, augment=True, seed=3)
    plain = SegmentationSamples(data, 64)[0]
    seen = set()
    for _ in range(12):
        x, y = a[0], b[0]
        assert torch.equal(x["image"], y["image"]) and torch.equal(x["mask"], y["mask"])
        # The object is the only bright red region: the mask must cover exactly those pixels.
        red = x["image"][0] > x["image"][1] + 1.0
        assert torch.equal(red, x["mask"].bool())
        assert x["mask"].sum() == plain["mask"].sum()
        seen.add(tuple(x["mask"].nonzero()[0].tolist()))
    assert len(seen) > 2  # the orientation changes from one access to the next


def test_loss_compares_upsampled_logits_with_a_full_resolution_target():
    target = _square_masks(1, 64)[:, None]
    low = torch.nn.functional.avg_pool2d(target, 4)
    good, parts = segmentation_loss((low * 2 - 1) * 20, torch.ones(1, 1), target)
    bad, _ = segmentation_loss(-(low * 2 - 1) * 20, torch.ones(1, 1), target)
    assert parts["iou"] > 0.9 and good < bad


def test_pretrain_max_steps_sets_the_run_length_and_the_schedule(tmp_path):
    _write_jacquard(tmp_path / "data", n=6)
    config = PretrainConfig(
        datasets=[f"jacquard:{tmp_path / 'data'}"], backbone="mobile_sam_tiny", batch_size=2, epochs=1,
        max_steps=5, warmup_steps=2, output_dir=str(tmp_path / "run"), lr=1e-3,
    )
    metrics = pretrain(config)
    assert metrics["global_step"] == 5  # more than one epoch of 2 steps: max_steps wins over epochs
    with pytest.raises(ValueError, match="warmup"):
        from graspsam.training.segmentation import SamSegmentationModule

        SamSegmentationModule(build_sam("mobile_sam_tiny"), total_steps=4, warmup_steps=4)


def test_pretrain_continues_from_init_checkpoint_in_bfloat16(tmp_path):
    _write_jacquard(tmp_path / "data", n=6)
    start = build_sam("mobile_sam_tiny", seed=7)
    save_sam(start, tmp_path / "start.safetensors")
    config = PretrainConfig(
        datasets=[f"jacquard:{tmp_path / 'data'}"], backbone="mobile_sam_tiny", batch_size=2, epochs=1,
        max_steps=1, output_dir=str(tmp_path / "run"), lr=1e-12, seed=0,
        init_checkpoint=str(tmp_path / "start.safetensors"), precision="bf16-mixed",
    )
    metrics = pretrain(config)
    assert metrics["global_step"] == 1 and metrics["precision"] == "bf16-mixed"
    assert metrics["init_checkpoint"] == str(tmp_path / "start.safetensors")  # the run says where it began
    done = build_sam("mobile_sam_tiny", checkpoint=tmp_path / "run" / "sam.safetensors")
    fresh = build_sam("mobile_sam_tiny", seed=0)  # what the run would have started from without it
    params = dict(done.named_parameters())
    # An lr of 1e-12 leaves the weights where they started: at the checkpoint's, not at seed 0's.
    assert all(torch.allclose(params[k], v, atol=1e-6) for k, v in start.named_parameters())
    assert not all(torch.allclose(params[k], v, atol=1e-3) for k, v in fresh.named_parameters())


def test_pretrain_config_checks_precision_and_init_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="precision"):
        PretrainConfig.from_dict({"datasets": ["jacquard:x"], "precision": "fp8"})
    missing = str(tmp_path / "nowhere.safetensors")
    with pytest.raises(ValueError, match=r"init_checkpoint .*nowhere\.safetensors does not exist"):
        PretrainConfig.from_dict({"datasets": ["jacquard:x"], "init_checkpoint": missing})
