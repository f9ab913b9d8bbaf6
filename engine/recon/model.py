"""Trainable surfel field (RoGS meshgrid) and the per-camera exposure model.

Parameters per surfel n (world frame, metres, z up; quaternions w, x, y, z):
- xy (buffer, fixed): the grid cell centre.
- z: height of the centre.
- quats: rotation of the surfel's tangent frame (normalised by the renderer).
- log_scales (2): log std along the tangent axes; the third scale is 0 (flat).
- opacity_logits: opacity = sigmoid.
- rgb_logits (3): colour in [0, 1] = sigmoid, initialised to 0.5.
- class_logits (K): class probabilities = softmax, initialised to 0, so a surfel that
  never receives semantic evidence has uniform probabilities and argmax 0 (MASK).

`Exposure` holds (a, b) per exposure group (one per trip and camera): a rendered
colour I becomes exp(a) I + b, per channel, before it meets the image.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from engine.recon.field import SurfelGrid

MASK_CLASS = 0  # class id of "not road-related / unobserved" (mapping.conventions.RoadClass.MASK)


class SurfelModel(nn.Module):
    """The optimised surfel field of one trip or trip group."""

    def __init__(self, grid: SurfelGrid, num_classes: int = 6, *, opacity_init: float = 0.99, scale_init: float = 0.6,
                 device: str | torch.device = "cpu"):
        super().__init__()
        if not isinstance(grid, SurfelGrid):
            raise TypeError(f"grid must be a SurfelGrid, got {type(grid).__name__}")
        if num_classes < 2:
            raise ValueError(f"num_classes must be >= 2, got {num_classes}")
        n = grid.num_surfels
        f32 = dict(dtype=torch.float32, device=device)
        self.spacing = float(grid.spacing)
        self.register_buffer("xy", torch.as_tensor(grid.means[:, :2], **f32).contiguous())
        self.register_buffer("neighbours", torch.as_tensor(grid.neighbours, dtype=torch.int64, device=device))
        self.z = nn.Parameter(torch.as_tensor(grid.means[:, 2], **f32).clone())
        self.quats = nn.Parameter(torch.as_tensor(grid.quats, **f32).clone())
        self.log_scales = nn.Parameter(torch.full((n, 2), math.log(scale_init * grid.spacing), **f32))
        self.opacity_logits = nn.Parameter(torch.full((n,), math.log(opacity_init / (1 - opacity_init)), **f32))
        self.rgb_logits = nn.Parameter(torch.zeros((n, 3), **f32))  # sigmoid(0) = 0.5
        self.class_logits = nn.Parameter(torch.zeros((n, num_classes), **f32))

    @property
    def num_surfels(self) -> int:
        return int(self.z.shape[0])

    @property
    def num_classes(self) -> int:
        return int(self.class_logits.shape[1])

    def means(self, idx: torch.Tensor | None = None) -> torch.Tensor:
        """(M, 3) centres of the surfels idx (all when None)."""
        xy = self.xy if idx is None else self.xy[idx]
        z = self.z if idx is None else self.z[idx]
        return torch.cat([xy, z[:, None]], dim=1)

    def render_inputs(self, idx: torch.Tensor | None = None,
                      valid: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        """(means, quats, scales, opacities, features) for engine.kernels.render_surfels.

        features (M, 3 + K) = sigmoid colour, then softmax class probabilities, so one
        render composites both. valid (M,) bool: entries that are False get opacity 0
        (padding; the renderer culls them).
        """
        pick = (lambda t: t) if idx is None else (lambda t: t[idx])
        feats = torch.cat([torch.sigmoid(pick(self.rgb_logits)), torch.softmax(pick(self.class_logits), dim=1)], dim=1)
        opacities = torch.sigmoid(pick(self.opacity_logits))
        if valid is not None:
            opacities = opacities * valid
        return self.means(idx), pick(self.quats), torch.exp(pick(self.log_scales)), opacities, feats


class Exposure(nn.Module):
    """exp(a) I + b per exposure group and channel (the reference uses one scalar a, b per camera)."""

    def __init__(self, num_groups: int, device: str | torch.device = "cpu"):
        super().__init__()
        if num_groups < 1:
            raise ValueError(f"num_groups must be >= 1, got {num_groups}")
        self.a = nn.Parameter(torch.zeros((num_groups, 3), dtype=torch.float32, device=device))
        self.b = nn.Parameter(torch.zeros((num_groups, 3), dtype=torch.float32, device=device))

    def forward(self, group: int, rgb: torch.Tensor) -> torch.Tensor:
        """rgb (..., 3) rendered colour of an image of exposure group `group`."""
        return rgb * torch.exp(self.a[group]) + self.b[group]


def camera_extent(cam_centres: np.ndarray) -> float:
    """3DGS scene scale: 1.1 x the largest distance of a camera centre from their mean (metres)."""
    c = np.asarray(cam_centres, dtype=np.float64).reshape(-1, 3)
    return float(1.1 * np.linalg.norm(c - c.mean(0), axis=1).max()) if len(c) else 0.0
