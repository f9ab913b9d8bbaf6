"""Losses of the surfel optimisation (one view per step).

Images are channel-last (H, W, 3) float in [0, 1]; segmentations (H, W) int64 road
classes with 0 = MASK; masks (H, W) float {0, 1}. Per-pixel losses are means over the
loss mask; the z regularisers are sums over the view's culled surfels, as the reference
(its weights assume sums).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from engine.recon.model import MASK_CLASS

LOG_EPS = 1e-6  # floor of composited probabilities under the log: a pixel's NLL is at most ~13.8


def open_mask(mask: torch.Tensor, size: int) -> torch.Tensor:
    """Morphological opening (erode, then dilate) of an (H, W) {0, 1} mask with a size x size square.

    Pixels beyond the border count as set for the erosion (as OpenCV's default), so the
    opening does not eat the image border.
    """
    if size <= 1:
        return mask
    lo = size // 2  # OpenCV's anchor: both passes look at offsets -lo .. size - 1 - lo
    hi = size - 1 - lo
    m = mask[None, None]
    # erosion = 1 - dilation of the complement; the complement is 0 beyond the border
    eroded = 1.0 - F.max_pool2d(F.pad(1.0 - m, (lo, hi, lo, hi)), size, stride=1)
    dilated = F.max_pool2d(F.pad(eroded, (lo, hi, lo, hi)), size, stride=1)  # 0 beyond the border: no growth
    return dilated[0, 0]


def loss_mask(depth: torch.Tensor, seg: torch.Tensor, depth_min: float, depth_max: float, open_px: int) -> torch.Tensor:
    """(H, W) float: rendered depth in (depth_min, depth_max) and segmentation not MASK, opened."""
    valid = (depth.detach() > depth_min) & (depth.detach() < depth_max) & (seg != MASK_CLASS)
    return open_mask(valid.to(depth.dtype), open_px)


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean absolute error over masked pixels and channels; 0 for an empty mask."""
    err = (pred - target).abs().sum(-1) * mask
    return err.sum() / (pred.shape[-1] * mask.sum()).clamp_min(1.0)


def semantic_nll(probs: torch.Tensor, seg: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over masked pixels of -log p[seg], p (H, W, K) the composited class probabilities.

    An unnormalised composite sums to the pixel's alpha, so the loss then also asks for
    full coverage (see ReconConfig.coverage_normalised).
    """
    p = probs.gather(-1, seg[..., None]).squeeze(-1)
    nll = -torch.log(p.clamp_min(LOG_EPS)) * mask
    return nll.sum() / mask.sum().clamp_min(1.0)


def z_smoothness(z: torch.Tensor, neighbours: torch.Tensor, idx: torch.Tensor,
                 valid: torch.Tensor | None = None) -> torch.Tensor:
    """sum over surfels idx (where valid) of the mean over their existing 4-neighbours of (z_nb - z)^2."""
    nb = neighbours[idx]
    has = nb >= 0
    diff = z[nb.clamp_min(0)] - z[idx][:, None]
    per = (diff.square() * has).sum(1) / has.sum(1).clamp_min(1)
    return (per if valid is None else per * valid).sum()


def z_lidar(z: torch.Tensor, target: torch.Tensor, has_target: torch.Tensor, idx: torch.Tensor,
            valid: torch.Tensor | None = None, offset: torch.Tensor | None = None) -> torch.Tensor:
    """sum over surfels idx (where valid) with a LiDAR target of (z - offset - target)^2 (offset: a scalar
    tensor, the height correction of the targets' trip; None = 0)."""
    zi = z[idx] if offset is None else z[idx] - offset
    d = (zi - target[idx]).square() * has_target[idx]
    return (d if valid is None else d * valid).sum()
