"""LSS lift-splat: per-camera depth distributions x context features, sum-pooled into a BEV grid.

Conventions
- Image pixels: continuous coordinates with pixel centres at k + 0.5 (mapping.conventions).
  A feature cell (i, j) at stride s stands for the input-image point ((j + 0.5) s, (i + 0.5) s).
  Cells whose point lies outside the unpadded input image are dropped by the splat.
- img_aug (3, 3) maps original-image pixels to input-image pixels (resize, crop, flip,
  rotation; affine, last row [0, 0, 1]); intrinsics K belong to the original image.
  A frustum point of depth d (camera z, metres) at input pixel p lies at
  cam_to_ego @ (d * K^-1 img_aug^-1 [p, 1]).
- Depth bins: bin k covers camera z in [start + k step, start + (k + 1) step), its
  frustum point sits at the bin centre.
- BEV features (B, C, H, W) follow the BEV raster orientation of mapping.conventions:
  row r grows with -x (row 0 at the front edge x = x_max), column c grows with -y
  (column 0 at the left edge y = y_max). A point lands in
  row floor((x_max - x) / res), column floor((y_max - y) / res); points outside the
  range or z_range are dropped.
- The splat (engine.kernels.bev_splat.splat_bev) sums depth_prob x context per BEV cell
  without materialising their outer product (B N D h w C values), in float32 under AMP.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from engine.kernels.bev_splat import splat_bev
from mapping.conventions import BevGrid
from mapping.model.depth_net import DepthNet, camera_params


@dataclass(frozen=True)
class DepthBins:
    """Uniform depth bins along the camera z axis, metres."""

    start: float
    stop: float
    step: float

    def __post_init__(self) -> None:
        if not (0 < self.start < self.stop and self.step > 0):
            raise ValueError(f"DepthBins needs 0 < start < stop and step > 0, got {(self.start, self.stop, self.step)}")

    @property
    def num_bins(self) -> int:
        return int(round((self.stop - self.start) / self.step))

    def centres(self, device: torch.device | str | None = None) -> torch.Tensor:
        """(D,) float32 depth of each bin's frustum points."""
        return self.start + (torch.arange(self.num_bins, device=device, dtype=torch.float32) + 0.5) * self.step

    def index(self, depth: torch.Tensor) -> torch.Tensor:
        """Bin index of each depth (any shape), int64; -1 outside [start, start + D step) or not finite."""
        k = torch.floor((depth - self.start) / self.step)
        ok = torch.isfinite(k) & (k >= 0) & (k < self.num_bins)
        return torch.where(ok, k, torch.full_like(k, -1)).long()


def pixels_to_ego(
    intrinsics: torch.Tensor, cam_to_ego: torch.Tensor, img_aug: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N, 3, 3) M and (B, N, 3) t with ego = d * M @ [u, v, 1] + t for input pixel (u, v) at depth d."""
    m = cam_to_ego[..., :3, :3] @ torch.linalg.inv(intrinsics) @ torch.linalg.inv(img_aug)
    return m, cam_to_ego[..., :3, 3]


def frustum_points(
    feat_hw: tuple[int, int],
    stride: int,
    bins: DepthBins,
    intrinsics: torch.Tensor,
    cam_to_ego: torch.Tensor,
    img_aug: torch.Tensor,
) -> torch.Tensor:
    """(B, N, D, h, w, 3) ego-frame points of every depth bin of every feature cell (float32 or float64)."""
    h, w = feat_hw
    dev, dt = intrinsics.device, torch.promote_types(intrinsics.dtype, torch.float32)
    m, t = pixels_to_ego(intrinsics.to(dt), cam_to_ego.to(dt), img_aug.to(dt))
    rows = (torch.arange(h, device=dev, dtype=dt) + 0.5) * stride
    v, u = torch.meshgrid(rows, (torch.arange(w, device=dev, dtype=dt) + 0.5) * stride, indexing="ij")
    rays = torch.einsum("bnij,hwj->bnhwi", m, torch.stack([u, v, torch.ones_like(u)], dim=-1))  # (B, N, h, w, 3)
    d = bins.centres(dev).to(dt).view(1, 1, -1, 1, 1, 1)
    return d * rays[:, :, None] + t[:, :, None, None, None, :]


def bev_cells(points: torch.Tensor, grid: BevGrid, z_range: tuple[float, float]) -> torch.Tensor:
    """Flat BEV cell index row * W + col of each ego point (..., 3), int64; -1 where it is dropped."""
    x, y, z = points.unbind(-1)
    row = torch.floor((grid.x_range[1] - x) / grid.resolution)
    col = torch.floor((grid.y_range[1] - y) / grid.resolution)
    ok = (row >= 0) & (row < grid.height) & (col >= 0) & (col < grid.width) & (z >= z_range[0]) & (z < z_range[1])
    flat = row * grid.width + col
    return torch.where(ok, flat, torch.full_like(flat, -1)).long()


class BevEncoder(nn.Module):
    """Three conv-BN-ReLU layers, the middle one of stride k (MapTRv2's LSS downsample block).

    At k = 1 it spreads the sparse splat of coarse feature maps over neighbouring cells.
    """

    def __init__(self, channels: int, stride: int):
        super().__init__()
        layers: list[nn.Module] = []
        for s in (1, stride, 1):
            layers += [nn.Conv2d(channels, channels, 3, s, 1, bias=False), nn.BatchNorm2d(channels), nn.ReLU(True)]
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class LiftSplat(nn.Module):
    """Image features of every camera -> BEV features on `grid` and depth logits.

    `splat` is the pooling op (depth_prob, context, cells, (H, W)) -> (B, C, H, W): the warp
    kernel; tests and benchmarks swap in its pure-torch twin on an instance.
    """

    splat = staticmethod(splat_bev)

    def __init__(
        self,
        grid: BevGrid,
        bins: DepthBins,
        z_range: tuple[float, float],
        channels: int,
        splat_downsample: int,
        depth_net: DepthNet,
    ):
        super().__init__()
        self.grid = grid
        self.splat_grid = grid.with_resolution(grid.resolution / splat_downsample)
        self.bins = bins
        self.z_range = tuple(z_range)
        self.depth_net = depth_net
        self.encoder = BevEncoder(channels, splat_downsample)

    def forward(
        self,
        feats: torch.Tensor,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
        img_aug: torch.Tensor,
        stride: int,
        image_hw: tuple[int, int],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """feats (B, N, Cin, h, w) at `stride` of input images of size image_hw (before padding).

        Returns BEV features (B, C, H, W) on `grid` and depth logits (B, N, D, h, w).
        """
        b, n, _, h, w = feats.shape
        with torch.autocast(feats.device.type, enabled=False):  # geometry stays in float32 under AMP
            cam = camera_params(intrinsics, cam_to_ego, img_aug, image_hw).flatten(0, 1)
        depth_logits, context = self.depth_net(feats.flatten(0, 1), cam)
        depth_logits = depth_logits.view(b, n, -1, h, w)
        with torch.autocast(feats.device.type, enabled=False):
            cells = self.splat_cells((h, w), stride, intrinsics, cam_to_ego, img_aug, image_hw)
            prob = depth_logits.to(torch.promote_types(depth_logits.dtype, torch.float32)).softmax(dim=2)
            bev = self.splat(prob, context.view(b, n, -1, h, w), cells, self.splat_grid.shape)
        return self.encoder(bev.to(feats.dtype)), depth_logits

    def splat_cells(
        self,
        feat_hw: tuple[int, int],
        stride: int,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
        img_aug: torch.Tensor,
        image_hw: tuple[int, int],
    ) -> torch.Tensor:
        """(B, N, D, h, w) flat splat-grid cell of every frustum point, -1 where it is dropped."""
        points = frustum_points(feat_hw, stride, self.bins, intrinsics, cam_to_ego, img_aug)
        cells = bev_cells(points, self.splat_grid, self.z_range)
        return cells.masked_fill(~_inside_image(feat_hw, stride, image_hw, intrinsics.device), -1)


def _inside_image(feat_hw: tuple[int, int], stride: int, image_hw: tuple[int, int], device: torch.device):
    """(h, w) bool: the cell's image point lies in the unpadded input image."""
    h, w = feat_hw
    rows = (torch.arange(h, device=device) + 0.5) * stride < image_hw[0]
    cols = (torch.arange(w, device=device) + 0.5) * stride < image_hw[1]
    return rows[:, None] & cols[None, :]
