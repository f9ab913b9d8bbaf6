"""Prediction heads: per-layer class and point branches of the decoder, BEV / PV segmentation.

Class logits are for sigmoid / focal training (no background class); the point branch
predicts offsets in inverse-sigmoid space of normalised BEV points (mapping.conventions
.normalize_points: u along ego x, v along ego y, both in [0, 1] over the BEV range).
"""

from __future__ import annotations

import math

import torch
from torch import nn

FOCAL_PRIOR = 0.01  # initial foreground probability of the class logits (RetinaNet / DETR practice)


def class_branch(channels: int, num_classes: int, hidden_layers: int = 2) -> nn.Sequential:
    layers: list[nn.Module] = []
    for _ in range(hidden_layers):
        layers += [nn.Linear(channels, channels), nn.LayerNorm(channels), nn.ReLU(inplace=True)]
    last = nn.Linear(channels, num_classes)
    # Start with every query at a low score so the focal loss is not swamped by easy negatives.
    nn.init.constant_(last.bias, -math.log((1 - FOCAL_PRIOR) / FOCAL_PRIOR))
    return nn.Sequential(*layers, last)


def point_branch(channels: int, hidden_layers: int = 2) -> nn.Sequential:
    layers: list[nn.Module] = []
    for _ in range(hidden_layers):
        layers += [nn.Linear(channels, channels), nn.ReLU(inplace=True)]
    last = nn.Linear(channels, 2)
    # Zero offsets at the start: the first prediction of every layer is its reference point.
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    return nn.Sequential(*layers, last)


class SegHead(nn.Module):
    """conv3x3-ReLU-conv1x1 logits (MapTRv2's BEV and PV seg heads): (B, Cin, h, w) -> (B, K, h, w)."""

    def __init__(self, in_channels: int, num_classes: int, mid_channels: int = 0):
        super().__init__()
        mid = mid_channels or in_channels
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, mid, 3, padding=1, bias=False), nn.ReLU(inplace=True), nn.Conv2d(mid, num_classes, 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """logit(x) with x clamped to [eps, 1 - eps], as MapTR / Deformable DETR refine."""
    x = x.clamp(0.0, 1.0)
    return torch.log(x.clamp(min=eps) / (1.0 - x).clamp(min=eps))
