"""ResNet image backbone in torchvision's layout, so torchvision checkpoints load by name.

Parameter names equal torchvision's resnet (conv1, bn1, layer1.0.conv1, ...,
layerK.0.downsample.{0,1}); the classifier (fc) is absent and its keys are dropped
when loading. Strides: stem 4, stages 1..4 at 4, 8, 16, 32 (stride on the 3x3 conv
of a bottleneck, torchvision's "v1.5"). Input: normalised images (B, 3, H, W).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from torch import nn

from mapping.data.checkpoint import load_checkpoint
from mapping.model.config import BackboneConfig

STAGE_STRIDES = (4, 8, 16, 32)
_CLASSIFIER_KEYS = ("fc.weight", "fc.bias")

def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride, 1, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = _conv3x3(cin, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """forward(x) -> features of the requested stages (1..4), finest first."""

    def __init__(self, cfg: BackboneConfig, out_stages: Sequence[int] = (4,)):
        super().__init__()
        if not out_stages or not set(out_stages) <= {1, 2, 3, 4} or list(out_stages) != sorted(set(out_stages)):
            raise ValueError(f"out_stages must be increasing stage indices in 1..4, got {tuple(out_stages)}")
        self.cfg = cfg
        self.out_stages = tuple(out_stages)
        block = BasicBlock if cfg.block == "basic" else Bottleneck
        self.conv1 = nn.Conv2d(3, cfg.stem_width, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(cfg.stem_width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = cfg.stem_width
        # Stages past the last requested one would get no gradient: build only what is used.
        self.num_stages = max(self.out_stages)
        self.stage_channels: list[int] = []
        for k in range(self.num_stages):
            planes, stride = cfg.widths[k], 1 if k == 0 else 2
            cout = planes * block.expansion
            down = None
            if stride != 1 or cin != cout:
                down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
            blocks = [block(cin, planes, stride, down)] + [block(cout, planes) for _ in range(cfg.layers[k] - 1)]
            self.add_module(f"layer{k + 1}", nn.Sequential(*blocks))
            self.stage_channels.append(cout)
            cin = cout
        self._init_weights()
        if cfg.weights:
            load_torchvision_state_dict(self, cfg.weights)
        self._freeze()

    @property
    def out_channels(self) -> list[int]:
        return [self.stage_channels[k - 1] for k in self.out_stages]

    @property
    def out_strides(self) -> list[int]:
        return [STAGE_STRIDES[k - 1] for k in self.out_stages]

    def _init_weights(self) -> None:
        for m in self.modules():  # torchvision's init
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _frozen_modules(self) -> list[nn.Module]:
        if self.cfg.frozen_stages < 0:
            return []
        mods: list[nn.Module] = [self.conv1, self.bn1]
        mods += [getattr(self, f"layer{k}") for k in range(1, min(self.cfg.frozen_stages, self.num_stages) + 1)]
        return mods

    def _freeze(self) -> None:
        for m in self._frozen_modules():
            for p in m.parameters():
                p.requires_grad_(False)
        if self.cfg.frozen_bn:
            for m in self.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.weight.requires_grad_(False)
                    m.bias.requires_grad_(False)

    def train(self, mode: bool = True) -> "ResNet":
        super().train(mode)
        # Frozen parts keep eval-mode BN so their running statistics stay the pretrained ones.
        for m in self._frozen_modules():
            m.eval()
        if self.cfg.frozen_bn:
            for m in self.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        return self

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        feats = []
        for k in range(1, self.num_stages + 1):
            x = getattr(self, f"layer{k}")(x)
            if k in self.out_stages:
                feats.append(x)
        return feats


def load_torchvision_state_dict(module: ResNet, path: str | Path) -> None:
    """Load a torchvision-format ResNet state dict with strict key and shape matching.

    The classifier keys (fc.*) are dropped; keys of stages the module does not build
    (it stops at its last output stage) are dropped too. Anything else missing,
    unexpected or of another shape raises ValueError naming the file and the keys.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"model.backbone.weights: no such file {str(path)!r}")
    state = load_checkpoint(path, "model.backbone.weights")
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        got = type(state).__name__
        raise TypeError(f"{path}: expected a torchvision-format state dict (name -> tensor), got {got}")
    unused_stages = tuple(f"layer{k}." for k in range(module.num_stages + 1, 5))
    state = {k: v for k, v in state.items() if k not in _CLASSIFIER_KEYS and not k.startswith(unused_stages)}
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(
            f"{path}: state dict does not match the ResNet ({module.cfg.block}, layers {module.cfg.layers}, "
            f"widths {module.cfg.widths}): missing keys {missing[:8]}{' ...' if len(missing) > 8 else ''}, "
            f"unexpected keys {unexpected[:8]}{' ...' if len(unexpected) > 8 else ''}"
        )
    for k, v in state.items():
        if v.shape != own[k].shape:
            raise ValueError(f"{path}: {k} has shape {tuple(v.shape)}, the ResNet expects {tuple(own[k].shape)}")
    module.load_state_dict(state, strict=True)
