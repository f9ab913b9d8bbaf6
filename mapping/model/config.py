"""Typed schema of the Hydra group `model` (presets in conf/model/*.yaml).

Frozen dataclasses (mapping.configs makes their OmegaConf nodes writable for merging);
each validates itself in __post_init__ and turns list values (what OmegaConf.to_object
gives for tuple fields) back into tuples, so a built config is a hashable value.

Units: metres for ranges and resolutions, pixels for image sizes; stage indices count
ResNet stages 1..4 (stride 4, 8, 16, 32).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from mapping.conventions import MODEL_BEV_RESOLUTION, NUM_POINTS


def _tuple(obj: object, name: str) -> None:
    value = getattr(obj, name)
    if isinstance(value, list):
        object.__setattr__(obj, name, tuple(value))


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


@dataclass(frozen=True)
class BackboneConfig:
    """A ResNet: torchvision layout (names, strides) with free block counts and widths."""

    block: str = "bottleneck"  # "basic" (ResNet-18/34) or "bottleneck" (ResNet-50/101)
    layers: tuple[int, ...] = (3, 4, 6, 3)  # blocks per stage 1..4
    widths: tuple[int, ...] = (64, 128, 256, 512)  # planes per stage (x4 out for bottleneck)
    stem_width: int = 64
    weights: Optional[str] = None  # torchvision-format state dict (.pth); None: random init
    frozen_stages: int = -1  # -1 none; 0 stem; k stem + stages 1..k (no grad, eval-mode BN)
    frozen_bn: bool = False  # every BN in eval mode with fixed affine parameters

    def __post_init__(self) -> None:
        for name in ("layers", "widths"):
            _tuple(self, name)
        p = "model.backbone"
        _check(self.block in ("basic", "bottleneck"), f"{p}.block must be 'basic' or 'bottleneck', got {self.block!r}")
        _check(len(self.layers) == 4 and min(self.layers) >= 1, f"{p}.layers must be 4 counts >= 1, got {self.layers}")
        _check(len(self.widths) == 4 and min(self.widths) >= 1, f"{p}.widths must be 4 widths >= 1, got {self.widths}")
        _check(-1 <= self.frozen_stages <= 4, f"{p}.frozen_stages must be in [-1, 4], got {self.frozen_stages}")
        _check(
            self.weights is not None or (self.frozen_stages < 0 and not self.frozen_bn),
            f"{p}.frozen_stages / frozen_bn freeze pretrained weights; without {p}.weights "
            "they would freeze the random init",
        )


@dataclass(frozen=True)
class NeckConfig:
    """FPN over the listed backbone stages; the model reads its finest output."""

    in_stages: tuple[int, ...] = (4,)  # MapTRv2 R50: C5 only, stride 32
    channels: int = 256

    def __post_init__(self) -> None:
        _tuple(self, "in_stages")
        s = self.in_stages
        _check(
            len(s) >= 1 and all(1 <= k <= 4 for k in s) and list(s) == sorted(set(s)),
            f"model.neck.in_stages must be increasing stage indices in 1..4, got {s}",
        )
        _check(self.channels >= 1, f"model.neck.channels must be >= 1, got {self.channels}")


@dataclass(frozen=True)
class ViewTransformConfig:
    """LSS lift-splat into the model BEV grid (mapping.conventions.model_bev_grid)."""

    bev_resolution: float = MODEL_BEV_RESOLUTION  # metres per BEV feature cell
    splat_downsample: int = 2  # splat at bev_resolution / k, then a stride-k conv block (MapTRv2: 2)
    depth_bins: tuple[float, float, float] = (1.0, 35.0, 0.5)  # start, stop, step in metres (camera z)
    z_range: tuple[float, float] = (-2.0, 2.0)  # ego z kept by the splat, metres (origin on the ground)
    channels: int = 256  # context = BEV feature channels
    depth_mid_channels: int = 256
    depth_blocks: int = 3  # residual blocks of the depth branch
    depth_aspp_channels: int = 96  # 0 disables the ASPP of the depth branch
    camera_aware: bool = True  # SE gating of depth/context by an MLP of the camera parameters

    def __post_init__(self) -> None:
        for name in ("depth_bins", "z_range"):
            _tuple(self, name)
        _check(self.bev_resolution > 0, f"model.view.bev_resolution must be > 0, got {self.bev_resolution}")
        p = "model.view"
        _check(self.splat_downsample in (1, 2), f"{p}.splat_downsample must be 1 or 2, got {self.splat_downsample}")
        _check(len(self.depth_bins) == 3, f"{p}.depth_bins must be (start, stop, step), got {self.depth_bins}")
        lo, hi, step = self.depth_bins
        _check(0 < lo < hi and step > 0, f"{p}.depth_bins needs 0 < start < stop and step > 0, got {self.depth_bins}")
        z = self.z_range
        _check(len(z) == 2 and z[0] < z[1], f"{p}.z_range must be (min, max), got {z}")
        _check(min(self.depth_blocks, self.depth_aspp_channels) >= 0, f"{p}.depth_blocks / depth_aspp_channels < 0")


@dataclass(frozen=True)
class DecoderConfig:
    """MapTRv2 decoder: hierarchical instance x point queries, sampling cross-attention."""

    num_queries: int = 50  # Q instance queries
    num_points: int = NUM_POINTS  # L point queries per instance
    layers: int = 6
    embed_dims: int = 256
    heads: int = 8
    ffn_dims: int = 512
    sampling_points: int = 4  # BEV samples per head and query in the cross-attention
    dropout: float = 0.1
    decoupled_attention: bool = True  # MapTRv2 inter-instance + intra-instance self-attention

    def __post_init__(self) -> None:
        for name in ("num_queries", "num_points", "layers", "embed_dims", "heads", "ffn_dims", "sampling_points"):
            _check(getattr(self, name) >= 1, f"model.decoder.{name} must be >= 1, got {getattr(self, name)}")
        _check(self.num_points >= 2, f"model.decoder.num_points must be >= 2, got {self.num_points}")
        _check(
            self.embed_dims % self.heads == 0,
            f"model.decoder.embed_dims ({self.embed_dims}) must be divisible by model.decoder.heads ({self.heads})",
        )
        _check(0.0 <= self.dropout < 1.0, f"model.decoder.dropout must be in [0, 1), got {self.dropout}")


@dataclass(frozen=True)
class ModelConfig:
    """The online map model. Images enter as RGB floats in [0, 1]."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    neck: NeckConfig = field(default_factory=NeckConfig)
    view: ViewTransformConfig = field(default_factory=ViewTransformConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    image_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)  # ImageNet, as torchvision weights expect
    image_std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    seg_channels: int = 0  # hidden channels of the BEV/PV seg heads; 0: the input's channels
    num_classes: int = 3  # decoder class head: the 3 map classes, 4 with lane centrelines (data.centerlines)

    def __post_init__(self) -> None:
        for name in ("image_mean", "image_std"):
            _tuple(self, name)
            _check(len(getattr(self, name)) == 3, f"model.{name} must have 3 values, got {getattr(self, name)}")
        _check(all(s > 0 for s in self.image_std), f"model.image_std must be > 0, got {self.image_std}")
        _check(self.seg_channels >= 0, f"model.seg_channels must be >= 0, got {self.seg_channels}")
        _check(self.num_classes in (3, 4), f"model.num_classes must be 3 (or 4: centrelines), got {self.num_classes}")
        _check(
            self.view.channels == self.decoder.embed_dims,
            f"model.view.channels ({self.view.channels}) must equal model.decoder.embed_dims "
            f"({self.decoder.embed_dims}): the decoder attends to the BEV features directly",
        )
