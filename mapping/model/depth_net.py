"""Camera-aware depth + context network of the LSS lift (BEVDepth / MapTRv2 DepthNet).

Per camera feature map (B*N, Cin, h, w) -> depth logits (B*N, D, h, w) and context
(B*N, C, h, w). The camera parameters enter through an MLP that gates the shared
features channel-wise (squeeze-excitation) before the two branches, so one network
serves cameras of different intrinsics, mounts and image augmentations.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from mapping.model.backbone import BasicBlock

NUM_CAMERA_PARAMS = 18


def camera_params(
    intrinsics: torch.Tensor, cam_to_ego: torch.Tensor, img_aug: torch.Tensor, image_hw: tuple[int, int]
) -> torch.Tensor:
    """(B, N, 18) scale-free description of each camera as the network sees its image.

    The first 6 values are the top two rows of the effective intrinsics img_aug @ K
    (the projection into the augmented image) divided by the image width / height, so
    resizing image and intrinsics together leaves them unchanged; the other 12 are the
    rotation and translation (metres) of cam_to_ego.
    """
    k_eff = img_aug @ intrinsics
    h, w = image_hw
    rows = torch.stack([k_eff[..., 0, :] * (1.0 / w), k_eff[..., 1, :] * (1.0 / h)], -2)  # no host-to-device copy
    return torch.cat([rows.flatten(-2), cam_to_ego[..., :3, :].flatten(-2)], dim=-1)


class _SqueezeExcite(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.reduce = nn.Conv2d(channels, channels, 1)
        self.expand = nn.Conv2d(channels, channels, 1)

    def forward(self, x: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
        return x * torch.sigmoid(self.expand(F.relu(self.reduce(gate))))


def _conv_bn_relu(cin: int, cout: int, k: int, dilation: int = 1) -> list[nn.Module]:
    pad = 0 if k == 1 else dilation
    conv = nn.Conv2d(cin, cout, k, padding=pad, dilation=dilation, bias=False)
    return [conv, nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


def _camera_mlp(channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(NUM_CAMERA_PARAMS, channels), nn.ReLU(inplace=True), nn.Linear(channels, channels))


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling (dilations 1, 6, 12, 18 + image pooling), as in BEVDepth."""

    def __init__(self, channels: int, mid_channels: int):
        super().__init__()

        self.branches = nn.ModuleList(
            nn.Sequential(*_conv_bn_relu(channels, mid_channels, 1 if d == 1 else 3, d)) for d in (1, 6, 12, 18)
        )
        self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), *_conv_bn_relu(channels, mid_channels, 1))
        self.project = nn.Sequential(*_conv_bn_relu(5 * mid_channels, channels, 1), nn.Dropout(0.5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs = [b(x) for b in self.branches]
        outs.append(self.pool(x).expand(-1, -1, *x.shape[-2:]))
        return self.project(torch.cat(outs, dim=1))


class DepthNet(nn.Module):
    def __init__(
        self,
        in_channels: int,
        mid_channels: int,
        context_channels: int,
        depth_bins: int,
        blocks: int = 3,
        aspp_channels: int = 96,
        camera_aware: bool = True,
    ):
        super().__init__()
        self.reduce = nn.Sequential(*_conv_bn_relu(in_channels, mid_channels, 3))
        self.camera_aware = camera_aware
        if camera_aware:
            self.depth_mlp, self.context_mlp = _camera_mlp(mid_channels), _camera_mlp(mid_channels)
            self.depth_se, self.context_se = _SqueezeExcite(mid_channels), _SqueezeExcite(mid_channels)
        self.context_conv = nn.Conv2d(mid_channels, context_channels, 1)
        layers: list[nn.Module] = [BasicBlock(mid_channels, mid_channels) for _ in range(blocks)]
        if aspp_channels > 0:
            layers.append(ASPP(mid_channels, aspp_channels))
        layers.append(nn.Conv2d(mid_channels, depth_bins, 1))
        self.depth_conv = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, cam: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B*N, Cin, h, w), cam (B*N, 18) -> depth logits (B*N, D, h, w), context (B*N, C, h, w)."""
        x = self.reduce(x)
        if self.camera_aware:
            if cam is None:
                raise ValueError("DepthNet(camera_aware=True) needs the camera parameters")
            cam = cam.to(x.dtype)
            depth_in = self.depth_se(x, self.depth_mlp(cam)[..., None, None])
            context_in = self.context_se(x, self.context_mlp(cam)[..., None, None])
        else:
            depth_in = context_in = x
        return self.depth_conv(depth_in), self.context_conv(context_in)
