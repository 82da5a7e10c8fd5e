"""GG-CNN (Morrison et al., RSS 2018): a 62k-parameter fully convolutional grasp network.

Published architecture (the PyTorch release): three strided convolutions (9x9/32/s3, 5x5/16/s2,
3x3/8/s2), three mirrored transposed convolutions back to the input resolution, and four 2x2 linear
heads for quality, cos 2θ, sin 2θ and width. At the published 300 x 300 input the output is 300 x 300.
With one input channel it has 62,420 parameters, the count in the reference notes.
"""

from __future__ import annotations

import torch
from torch import nn

FILTERS = (32, 16, 8, 8, 16, 32)
KERNELS = (9, 5, 3, 3, 5, 9)
STRIDES = (3, 2, 2, 2, 2, 3)


class GGCNN(nn.Module):
    """``forward(x [B, C, H, W]) -> (quality, cos, sin, width)`` each ``[B, 1, H', W']``.

    H' equals H at 300 px (the published size); at other sizes the caller resizes the maps.
    """

    def __init__(self, in_channels: int = 1) -> None:
        super().__init__()
        f, k, s = FILTERS, KERNELS, STRIDES
        self.features = nn.Sequential(
            nn.Conv2d(in_channels, f[0], k[0], stride=s[0], padding=3),
            nn.ReLU(inplace=True),
            nn.Conv2d(f[0], f[1], k[1], stride=s[1], padding=2),
            nn.ReLU(inplace=True),
            nn.Conv2d(f[1], f[2], k[2], stride=s[2], padding=1),
            nn.ReLU(inplace=True),
            nn.ConvTranspose2d(f[2], f[3], k[3], stride=s[3], padding=1, output_padding=1),
            nn.ReLU(inplace=True),
            nn.ConvTranspose2d(f[3], f[4], k[4], stride=s[4], padding=2, output_padding=1),
            nn.ReLU(inplace=True),
            nn.ConvTranspose2d(f[4], f[5], k[5], stride=s[5], padding=3, output_padding=1),
            nn.ReLU(inplace=True),
        )
        # Linear heads: the maps are regressed directly (no sigmoid), as published.
        self.pos_output = nn.Conv2d(f[5], 1, kernel_size=2)
        self.cos_output = nn.Conv2d(f[5], 1, kernel_size=2)
        self.sin_output = nn.Conv2d(f[5], 1, kernel_size=2)
        self.width_output = nn.Conv2d(f[5], 1, kernel_size=2)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.xavier_uniform_(m.weight, gain=1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        h = self.features(x)
        return self.pos_output(h), self.cos_output(h), self.sin_output(h), self.width_output(h)
