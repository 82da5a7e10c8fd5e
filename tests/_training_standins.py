"""Small stand-ins for the training/eval tests: a tiny prompt-conditioned grasp net and generated data.

Not a test module (no ``test_`` prefix); imported by tests/test_training_*.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset


@dataclass
class StandInFeatures:
    embedding: torch.Tensor
    interm: list[torch.Tensor]


@dataclass
class StandInOutput:
    mask: torch.Tensor
    quality: torch.Tensor
    angle_cos: torch.Tensor
    angle_sin: torch.Tensor
    width: torch.Tensor


class TinyGraspNet(nn.Module):
    """encode_image (optionally frozen) + decode conditioned on the first prompt point."""

    def __init__(self, frozen_encoder: bool = False, size: int = 32) -> None:
        super().__init__()
        self.image_encoder = nn.Conv2d(3, 8, 3, stride=4, padding=1)
        self.decoder = nn.Sequential(nn.Conv2d(8 + 2, 16, 3, padding=1), nn.ReLU(), nn.Conv2d(16, 5, 1))
        self.size = size
        self.encode_calls = 0
        if frozen_encoder:  # only a frozen encoder offers the cacheable split
            self.image_encoder.requires_grad_(False)
            self.encode_frozen = self._frozen_part

    def _frozen_part(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        self.encode_calls += images.shape[0]
        return {"e": self.image_encoder(images)}

    def complete_features(self, frozen: dict[str, torch.Tensor]) -> StandInFeatures:
        e = frozen["e"]
        return StandInFeatures(e, [e.permute(0, 2, 3, 1)])

    def encode_image(self, images: torch.Tensor) -> StandInFeatures:
        return self.complete_features(self._frozen_part(images))

    def decode(self, features, point_coords=None, point_labels=None, boxes=None) -> StandInOutput:
        e = features.embedding
        _, _, h, w = e.shape
        p = point_coords.shape[1]
        ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        outs = []
        for j in range(p):
            pt = point_coords[:, j, 0] / (self.size / h)  # [B, 2] in map pixels
            dx = (xs[None] - pt[:, 0, None, None]) / h
            dy = (ys[None] - pt[:, 1, None, None]) / h
            outs.append(self.decoder(torch.cat([e, dx[:, None], dy[:, None]], 1)))
        o = torch.stack(outs, 1)  # [B, P, 5, h, w]
        return StandInOutput(o[:, :, 0], o[:, :, 1], o[:, :, 2], o[:, :, 3], o[:, :, 4])

    def forward(self, images, point_coords=None, point_labels=None, boxes=None):
        return self.decode(self.encode_image(images), point_coords, point_labels, boxes)


class SquaresTensors(Dataset):
    """Already-tensorised items: a bright square on noise; the targets are the square's maps."""

    def __init__(self, n: int = 16, size: int = 32, seed: int = 0) -> None:
        self.n, self.size, self.seed = n, size, seed

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, i])
        s, h = self.size, self.size // 4
        img = rng.normal(0, 0.1, (3, s, s)).astype(np.float32)
        x0, y0 = rng.integers(0, s - 12, 2)
        img[:, y0 : y0 + 12, x0 : x0 + 12] += 1.0
        mask = np.zeros((h, h), np.float32)
        mask[y0 // 4 : (y0 + 12) // 4, x0 // 4 : (x0 + 12) // 4] = 1
        pt = np.array([[[x0 + 6, y0 + 6]]], np.float32)
        m = torch.from_numpy(mask)[None]
        return {
            "image": torch.from_numpy(img),
            "point_coords": torch.from_numpy(pt),
            "point_labels": torch.ones(1, 1, dtype=torch.long),
            "mask": m,
            "quality": m.clone(),
            "angle_cos": torch.ones_like(m),
            "angle_sin": torch.zeros_like(m),
            "width": 0.3 * m,
        }
