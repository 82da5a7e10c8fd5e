"""A tiny GraspSAM overfits one synthetic (image, prompt, mask, grasp maps) sample.

The loss here is a small local MSE (the real losses live in ``training/losses.py``): it only has to
show that the trainable parts can fit the targets through the frozen SAM.
"""

from __future__ import annotations

import math

import torch

from graspsam.modeling.graspsam import GraspOutput, GraspSAM
from graspsam.modeling.registry import build_graspsam


def synthetic_sample(
    model: GraspSAM,
) -> tuple[torch.Tensor, dict[str, torch.Tensor], dict[str, torch.Tensor]]:

    s, h = model.img_size, model.output_size
    g = torch.Generator().manual_seed(0)
    image = torch.randn(1, 3, s, s, generator=g)
    mask = torch.zeros(h, h)
    mask[h // 4 : 3 * h // 4, h // 4 : 3 * h // 4] = 1.0
    grasp = torch.zeros(h, h, dtype=torch.bool)
    grasp[3 * h // 8 : 5 * h // 8, 7 * h // 16 : 9 * h // 16] = True  # a compact grasp region
    theta = math.pi / 6
    targets = {
        "mask": mask,
        "quality": grasp.float(),
        "angle_cos": torch.where(grasp, math.cos(2 * theta), 1.0),  # background: angle 0
        "angle_sin": torch.where(grasp, math.sin(2 * theta), 0.0),
        "width": grasp.float() * 0.2,
    }
    # A 3-point prompt on the object, in model-input pixels.
    pts = torch.tensor([[0.5, 0.5], [0.4, 0.6], [0.6, 0.45]]) * s
    return image, {"point_coords": pts.view(1, 1, 3, 2)}, targets


def losses(out: GraspOutput, targets: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    mask = torch.mean((torch.sigmoid(out.mask[0, 0]) - targets["mask"]) ** 2)
    grasp = sum(
        torch.mean((getattr(out, k)[0, 0] - targets[k]) ** 2)
        for k in ("quality", "angle_cos", "angle_sin", "width")
    )
    return mask, grasp


def test_tiny_model_overfits_one_sample() -> None:
    model = build_graspsam("graspsam_tiny_rein", seed=0).train()
    image, prompt, targets = synthetic_sample(model)
    opt = torch.optim.Adam([p for _, p in model.trainable_parameters()], lr=1e-3)
    with torch.no_grad():
        first = losses(model(image, **prompt), targets)
    for _ in range(40):
        mask_loss, grasp_loss = losses(model(image, **prompt), targets)
        opt.zero_grad()
        (mask_loss + grasp_loss).backward()
        opt.step()
    with torch.no_grad():
        last = losses(model.eval()(image, **prompt), targets)
    mask_drop = 1 - last[0].item() / first[0].item()
    grasp_drop = 1 - last[1].item() / first[1].item()
    assert mask_drop > 0.9, f"mask loss {first[0]:.4f} -> {last[0]:.4f}"
    assert grasp_drop > 0.9, f"grasp loss {first[1]:.4f} -> {last[1]:.4f}"
