"""The online map model: ResNet -> FPN -> LSS -> BEV features -> MapTRv2 decoder + auxiliary heads.

Inputs (B batch, N cameras):
- images (B, N, 3, H, W) float RGB in [0, 1]; normalised inside with the config's
  mean / std and zero-padded at the bottom / right to a multiple of `size_divisor`
  (padding moves no pixel, so the geometry is unchanged).
- intrinsics (B, N, 3, 3) of the original images, cam_to_ego (B, N, 4, 4) (OpenCV
  camera frame -> ego frame), img_aug (B, N, 3, 3) original -> input image pixels
  (identity when None). See mapping.model.view_transform for the frustum conventions.

Outputs (MapOutputs): per decoder layer class logits and normalised points (u, v) =
normalize_points(x, y) of the ego frame; BEV seg logits on the model BEV grid (rows
along -x, columns along -y, mapping.conventions); PV seg and depth logits per camera at
the feature stride, on the padded image (h = ceil(H / size_divisor) * size_divisor /
feature_stride, likewise w). Map class channels are in MapClass order (divider,
ped_crossing, boundary) for the class logits and both segmentations; with cfg.num_classes = 4
the class logits have a fourth channel, CENTERLINE_CLASS (the segmentations stay 3 classes).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mapping.conventions import MAP_CLASS_NAMES, BevGrid, model_bev_grid
from mapping.model.backbone import STAGE_STRIDES, ResNet
from mapping.model.config import ModelConfig
from mapping.model.decoder import MapDecoder
from mapping.model.depth_net import DepthNet
from mapping.model.heads import SegHead
from mapping.model.neck import FPN
from mapping.model.view_transform import DepthBins, LiftSplat

NUM_MAP_CLASSES = len(MAP_CLASS_NAMES)


@dataclass(frozen=True)
class MapOutputs:
    """What one forward pass predicts; every tensor field holds logits unless named otherwise."""

    cls_logits: torch.Tensor  # (layers, B, Q, C) per decoder layer, sigmoid / focal style; C = cfg.num_classes
    points: torch.Tensor  # (layers, B, Q, L, 2) normalised (u along x, v along y) in [0, 1]
    bev_seg: torch.Tensor  # (B, 3, Hb, Wb) on bev_grid
    pv_seg: torch.Tensor  # (B, N, 3, h, w) per camera at feature_stride
    depth_logits: torch.Tensor  # (B, N, D, h, w); softmax over D gives the LSS depth distribution
    depth_bins: DepthBins  # the D bins of depth_logits (camera z, metres)
    bev_grid: BevGrid  # the raster of bev_seg and of the BEV features
    feature_stride: int  # input-image pixels per pv_seg / depth_logits cell

    @property
    def num_layers(self) -> int:
        return self.cls_logits.shape[0]


def _check_shape(name: str, t: torch.Tensor, shape: tuple[int, ...]) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {t.dtype}")


class MapModel(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        stages = cfg.neck.in_stages
        self.feature_stride = STAGE_STRIDES[stages[0] - 1]
        self.size_divisor = STAGE_STRIDES[stages[-1] - 1]  # every used level then halves exactly
        self.bev_grid = model_bev_grid(cfg.view.bev_resolution)
        self.depth_bins = DepthBins(*cfg.view.depth_bins)
        self.backbone = ResNet(cfg.backbone, out_stages=stages)
        self.neck = FPN(self.backbone.out_channels, cfg.neck.channels, num_outs=1)
        v = cfg.view
        depth_net = DepthNet(
            cfg.neck.channels,
            v.depth_mid_channels,
            v.channels,
            self.depth_bins.num_bins,
            v.depth_blocks,
            v.depth_aspp_channels,
            v.camera_aware,
        )
        self.view_transform = LiftSplat(
            self.bev_grid, self.depth_bins, v.z_range, v.channels, v.splat_downsample, depth_net
        )
        self.bev_seg_head = SegHead(v.channels, NUM_MAP_CLASSES, cfg.seg_channels)
        self.pv_seg_head = SegHead(cfg.neck.channels, NUM_MAP_CLASSES, cfg.seg_channels)
        self.decoder = MapDecoder(cfg.decoder, cfg.num_classes)
        self.register_buffer("image_mean", torch.tensor(cfg.image_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(cfg.image_std).view(1, 3, 1, 1), persistent=False)

    def feature_shape(self, image_hw: tuple[int, int]) -> tuple[int, int]:
        """(h, w) of pv_seg / depth_logits for input images of size image_hw."""
        d, s = self.size_divisor, self.feature_stride
        return (-(-image_hw[0] // d) * d // s, -(-image_hw[1] // d) * d // s)

    def forward(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
        img_aug: torch.Tensor | None = None,
    ) -> MapOutputs:
        if not isinstance(images, torch.Tensor) or images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be a (B, N, 3, H, W) tensor, got {tuple(getattr(images, 'shape', ()))}")
        if not images.is_floating_point():
            raise TypeError(f"images must be float RGB in [0, 1], got {images.dtype}")
        b, n, _, h_img, w_img = images.shape
        _check_shape("intrinsics", intrinsics, (b, n, 3, 3))
        _check_shape("cam_to_ego", cam_to_ego, (b, n, 4, 4))
        if img_aug is None:
            img_aug = torch.eye(3, dtype=intrinsics.dtype, device=intrinsics.device).expand(b, n, 3, 3)
        _check_shape("img_aug", img_aug, (b, n, 3, 3))

        x = (images.flatten(0, 1) - self.image_mean) / self.image_std
        d = self.size_divisor
        x = F.pad(x, (0, -w_img % d, 0, -h_img % d))
        feats = self.neck(self.backbone(x))[0]  # (B N, C, h, w)
        hf, wf = feats.shape[-2:]
        pv_seg = self.pv_seg_head(feats).view(b, n, NUM_MAP_CLASSES, hf, wf)
        bev, depth_logits = self.view_transform(
            feats.view(b, n, -1, hf, wf), intrinsics, cam_to_ego, img_aug, self.feature_stride, (h_img, w_img)
        )
        cls_logits, points = self.decoder(bev)
        return MapOutputs(
            cls_logits=cls_logits,
            points=points,
            bev_seg=self.bev_seg_head(bev),
            pv_seg=pv_seg,
            depth_logits=depth_logits,
            depth_bins=self.depth_bins,
            bev_grid=self.bev_grid,
            feature_stride=self.feature_stride,
        )
