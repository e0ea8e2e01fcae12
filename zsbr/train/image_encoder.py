"""The image side of the policy: a camera's frames -> a small feature vector.

As robomimic's VisualCore (conv backbone -> spatial softmax -> linear), with a small conv stack in
place of its ResNet18 so that training fits a CPU: 3x3 convolutions (the first two of stride 2),
a 1x1 convolution to K keypoint maps, a spatial softmax that turns each map into the expected
(x, y) of its activation in [-1, 1], and a linear layer to the feature size.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class SpatialSoftmax(nn.Module):
    """(N, C, H, W) -> (N, 2C): per channel, the softmax-weighted mean x and y over the map."""

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        n, c, h, w = maps.shape
        weights = F.softmax(maps.reshape(n, c, h * w), dim=-1).reshape(n, c, h, w)
        xs = torch.linspace(-1.0, 1.0, w, device=maps.device, dtype=maps.dtype)
        ys = torch.linspace(-1.0, 1.0, h, device=maps.device, dtype=maps.dtype)
        x = (weights.sum(dim=2) * xs).sum(dim=-1)
        y = (weights.sum(dim=3) * ys).sum(dim=-1)
        return torch.stack([x, y], dim=-1).reshape(n, 2 * c)


class ImageEncoder(nn.Module):
    """uint8 frames (..., H, W, 3) -> features (..., feature_dim)."""

    def __init__(self, channels: tuple[int, ...], keypoints: int, feature_dim: int):
        super().__init__()
        layers, width = [], 3
        for i, out in enumerate(channels):
            layers += [nn.Conv2d(width, out, kernel_size=3, stride=2 if i < 2 else 1, padding=1), nn.ReLU()]
            width = out
        layers.append(nn.Conv2d(width, keypoints, kernel_size=1))
        self.conv = nn.Sequential(*layers)
        self.keypoints = SpatialSoftmax()
        self.linear = nn.Linear(2 * keypoints, feature_dim)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        lead = frames.shape[:-3]
        x = frames.reshape(-1, *frames.shape[-3:]).permute(0, 3, 1, 2).float() / 255.0
        return self.linear(self.keypoints(self.conv(x))).reshape(*lead, -1)
