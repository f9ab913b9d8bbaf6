"""Feature pyramid network: lateral 1x1 convs, top-down nearest upsampling, 3x3 output convs.

Inputs are backbone features finest first; the outputs are the `num_outs` finest
levels of the top-down pyramid (coarser inputs still contribute through the top-down
path), all with `out_channels` channels, at the strides of their inputs.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


class FPN(nn.Module):
    def __init__(self, in_channels: Sequence[int], out_channels: int, num_outs: int = 1):
        super().__init__()
        if not in_channels:
            raise ValueError("FPN in_channels must list at least one level")
        if not 1 <= num_outs <= len(in_channels):
            raise ValueError(f"FPN num_outs must be in [1, {len(in_channels)}] (number of inputs), got {num_outs}")
        self.in_channels = tuple(in_channels)
        self.num_outs = num_outs
        self.lateral_convs = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        self.fpn_convs = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in range(num_outs))
        for m in self.modules():  # mmdet's FPN init
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, feats: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        if len(feats) != len(self.in_channels):
            raise ValueError(f"FPN expects {len(self.in_channels)} feature levels, got {len(feats)}")
        laterals = [conv(f) for conv, f in zip(self.lateral_convs, feats)]
        for i in range(len(laterals) - 1, 0, -1):
            # size= rather than scale_factor=2 so odd feature sizes still line up.
            up = F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:], mode="nearest")
            laterals[i - 1] = laterals[i - 1] + up
        return [conv(x) for conv, x in zip(self.fpn_convs, laterals[: self.num_outs])]
