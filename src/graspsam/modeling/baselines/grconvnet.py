"""GR-ConvNet (Kumra et al., IROS 2020), the ``grconvnet3`` generative residual network.

Published architecture: a 9x9 stride-1 convolution to ``channels``, two 4x4 stride-2 convolutions
(2x, 4x channels), five residual blocks of two 3x3 convolutions, two 4x4 stride-2 transposed
convolutions and a 9x9 one back to the input resolution, each followed by BatchNorm + ReLU (except the
last), then four 2x2 linear heads (quality, cos 2θ, sin 2θ, width) with optional dropout. With RGB-D
input and 32 channels it has 1,900,900 parameters, as the authors' arch.txt reports.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ResidualBlock(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        return x + self.bn2(self.conv2(y))


class GRConvNet(nn.Module):
    """``forward(x [B, C, H, W]) -> (quality, cos, sin, width)`` each ``[B, 1, H, W]`` for H, W
    multiples of 4 (224 published)."""

    def __init__(self, in_channels: int = 4, channels: int = 32, dropout: float = 0.0) -> None:
        super().__init__()
        c = channels
        self.conv1 = nn.Conv2d(in_channels, c, 9, stride=1, padding=4)
        self.bn1 = nn.BatchNorm2d(c)
        self.conv2 = nn.Conv2d(c, 2 * c, 4, stride=2, padding=1)
        self.bn2 = nn.BatchNorm2d(2 * c)
        self.conv3 = nn.Conv2d(2 * c, 4 * c, 4, stride=2, padding=1)
        self.bn3 = nn.BatchNorm2d(4 * c)
        self.res = nn.Sequential(*[ResidualBlock(4 * c) for _ in range(5)])
        self.conv4 = nn.ConvTranspose2d(4 * c, 2 * c, 4, stride=2, padding=1, output_padding=1)
        self.bn4 = nn.BatchNorm2d(2 * c)
        self.conv5 = nn.ConvTranspose2d(2 * c, c, 4, stride=2, padding=2, output_padding=1)
        self.bn5 = nn.BatchNorm2d(c)
        self.conv6 = nn.ConvTranspose2d(c, c, 9, stride=1, padding=4)
        self.pos_output = nn.Conv2d(c, 1, kernel_size=2)
        self.cos_output = nn.Conv2d(c, 1, kernel_size=2)
        self.sin_output = nn.Conv2d(c, 1, kernel_size=2)
        self.width_output = nn.Conv2d(c, 1, kernel_size=2)
        self.dropout = nn.Dropout(p=dropout)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.xavier_uniform_(m.weight, gain=1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.relu(self.bn2(self.conv2(x)))
        x = F.relu(self.bn3(self.conv3(x)))
        x = self.res(x)
        x = F.relu(self.bn4(self.conv4(x)))
        x = F.relu(self.bn5(self.conv5(x)))
        x = self.conv6(x)
        d = self.dropout
        return (
            self.pos_output(d(x)),
            self.cos_output(d(x)),
            self.sin_output(d(x)),
            self.width_output(d(x)),
        )
