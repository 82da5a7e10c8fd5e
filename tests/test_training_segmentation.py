"""Stage-1 promptable segmentation pretraining: prompts, loss, and that a tiny SAM learns."""

from __future__ import annotations

import torch

from graspsam.modeling.backbones import build_sam
from graspsam.training.segmentation import sample_prompts, save_sam, segmentation_loss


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
