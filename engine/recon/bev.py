"""Orthographic BEV render of an optimised surfel field at an ego pose.

The BEV raster is a mapping.conventions.BevGrid in the ego frame (rows along -x,
columns along -y, pixel centres at k + 0.5), usually the pseudo-label grid padded by a
margin (pseudo_label_grid().padded(80): 1360 x 760 at 5 cm). The camera looks straight
down from camera_height above the ego origin (engine.kernels.OrthoCameras.bev); pass
planar (gravity-aligned) poses so "down" is the world's -z, as the BEV GT uses.

Per pixel: class = argmax of the composited class probabilities; observed = accumulated
opacity above alpha_threshold and class != MASK (classes are MASK where not observed
because nothing was rendered); colour = composited colour / alpha; height = world z of
the expected depth (NaN where nothing was rendered). Coverage = observed fraction of the
unpadded range (the grid without pad_px on every side).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from engine.kernels.surfel_raster import OrthoCameras, render_surfels
from engine.recon.model import MASK_CLASS, SurfelModel

CULL_MARGIN = 1.0  # metres beyond the grid's range: surfels there can still reach a border pixel


@dataclass(frozen=True)
class BevRender:
    """One keyframe's BEV render over the (padded) grid."""

    classes: np.ndarray  # (H, W) uint8 road classes, MASK where not observed
    observed: np.ndarray  # (H, W) bool
    rgb: np.ndarray  # (H, W, 3) uint8 surfel colour (before any exposure)
    height: np.ndarray  # (H, W) float32 world z in metres, NaN where nothing was rendered
    alpha: np.ndarray  # (H, W) float32 accumulated opacity
    coverage: float  # observed fraction of the unpadded range


def _cull_box(xy: torch.Tensor, ego_to_world: np.ndarray, grid) -> torch.Tensor:
    """Indices of surfels whose centre lies in the grid's range (+ margin) in the pose's ego frame."""
    r = torch.as_tensor(ego_to_world[:2, :2], dtype=xy.dtype, device=xy.device)
    t = torch.as_tensor(ego_to_world[:2, 3], dtype=xy.dtype, device=xy.device)
    ego = (xy - t) @ r  # rows of R^T (x - t): the inverse of a rotation is its transpose
    (x0, x1), (y0, y1) = grid.x_range, grid.y_range
    m = CULL_MARGIN
    keep = (ego[:, 0] > x0 - m) & (ego[:, 0] < x1 + m) & (ego[:, 1] > y0 - m) & (ego[:, 1] < y1 + m)
    return torch.nonzero(keep).squeeze(1)


@torch.no_grad()
def render_bev(model: SurfelModel, ego_to_world: np.ndarray, grid, pad_px: int = 0, *,
               alpha_threshold: float = 0.5, camera_height: float = 50.0) -> BevRender:
    """BEV render of `model` over `grid` (a BevGrid, ego frame) at one planar ego pose (4, 4)."""
    pose = np.asarray(ego_to_world, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"ego_to_world must be a finite (4, 4) pose, got {pose.shape}")
    h, w = grid.height, grid.width
    if not (isinstance(pad_px, int) and 0 <= 2 * pad_px < min(h, w)):
        raise ValueError(f"pad_px must be an int in [0, {min(h, w) // 2}) for a {h} x {w} grid, got {pad_px!r}")
    dev = model.z.device
    idx = _cull_box(model.xy, pose, grid)
    cams = OrthoCameras.bev(pose, grid, camera_height=camera_height, depth_range=2.0 * camera_height, device=dev)
    out = render_surfels(*model.render_inputs(idx), cams)
    feat, alpha, depth = out.features[0], out.alpha[0], out.depth[0]
    rendered = alpha > alpha_threshold
    classes = torch.argmax(feat[..., 3:], dim=-1)  # ties (a never-seen surfel's uniform probabilities) -> MASK
    classes = torch.where(rendered, classes, torch.full_like(classes, MASK_CLASS)).to(torch.uint8)
    rgb = (feat[..., :3] / alpha.clamp_min(1e-6)[..., None]).clamp(0, 1) * rendered[..., None]
    observed = rendered & (classes != MASK_CLASS)
    # world z of the ego point (x, y, camera_height - depth), in float64 on the device (one copy of each raster
    # to the host: on a GPU the host's share of a render is then the copies, not arithmetic over 1 M pixels)
    xy = _cell_centres(grid, dev)
    z_ego = camera_height - depth.double()
    height = float(pose[2, 0]) * xy[..., 0] + float(pose[2, 1]) * xy[..., 1] + float(pose[2, 2]) * z_ego \
        + float(pose[2, 3])
    height = torch.where(alpha > 0, height, torch.full_like(height, float("nan"))).float()
    observed = observed.cpu().numpy()
    inner = observed[pad_px : h - pad_px, pad_px : w - pad_px]
    return BevRender(classes.cpu().numpy(), observed, (rgb * 255).round().to(torch.uint8).cpu().numpy(),
                     height.cpu().numpy(), alpha.float().cpu().numpy(), float(inner.mean()))


@functools.lru_cache(maxsize=8)
def _cell_centres(grid, device: torch.device) -> torch.Tensor:
    """(H, W, 2) float64 ego xy of the grid's pixel centres on the device (BevGrid.cell_centres_xy)."""
    return torch.as_tensor(grid.cell_centres_xy(), dtype=torch.float64, device=device)
