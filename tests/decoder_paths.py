"""Helper for the decoder-option tests: one model's outputs through the fast and the reference path."""

from __future__ import annotations

import torch

from graspsam.modeling.fast_paths import fast_paths


def outputs_both_paths(model: torch.nn.Module, images: int = 2, prompts: int = 3) -> tuple:
    """``(fast, reference)`` outputs of ``model`` (in eval mode) on random images and one-point prompts."""
    x = torch.randn(images, 3, model.img_size, model.img_size)
    coords = torch.rand(images, prompts, 1, 2) * model.img_size
    with torch.no_grad():
        out = model(x, point_coords=coords)
        with fast_paths(False):
            slow = model(x, point_coords=coords)
    return out, slow
