"""A procedural road scene for benchmarking reconstruction without a simulated world (benchmark data only).

Needs only numpy, scipy, torch and warp (the GPU bundle): an S-curved trajectory of
`length` metres (poses every frame_step metres), the RoGS meshgrid along it, a "truth"
field on it (asphalt-grey noise, a dashed centre line and solid edge lines 3.5 m either
side, curbs at 5.2 m, grass beyond; z a 5 cm wave), and six nuScenes-like cameras
(mounts and fields of view of mapping.data.synthetic.config.NUSCENES_CAMERAS) whose
images and segmentations are rendered from the truth with the surfel renderer itself.
The reconstruction then starts from the flat pose plane with grey, uncertain surfels,
so losses, loss masks and visible-surfel counts behave as on real data.

At the reference scale (length 307 m, spacing 0.05 m, radius 7 m, 800 x 225 px, a frame
every 0.7 m) the field has ~1.8 M surfels and ~2600 views, as the reference's two
nuScenes scenes (1.8 M surfels, 2774 images).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from engine.kernels.surfel_raster import render_surfels
from engine.recon.field import SurfelGrid, build_surfel_grid
from engine.recon.views import ReconViews, cull_view, make_views

# (yaw deg, x, y, z, horizontal fov deg) of the six nuScenes-like cameras
MOUNTS = ((0.0, 1.70, 0.02, 1.51, 64.0), (-55.0, 1.55, -0.49, 1.50, 64.0), (55.0, 1.52, 0.49, 1.51, 64.0),
          (180.0, 0.03, 0.0, 1.57, 90.0), (110.0, 1.04, 0.48, 1.56, 64.0), (-110.0, 1.04, -0.48, 1.56, 64.0))
CROP_TOP = 0.5  # the sky half of an 800 x 450 image is cut
PRINCIPAL_Y = 0.546  # cy of the uncropped image / its height


@dataclass(frozen=True)
class SyntheticRoad:
    poses: np.ndarray  # (P, 4, 4) ego poses
    views: ReconViews
    grid: SurfelGrid
    truth_z: np.ndarray  # (N,) true height of every surfel
    lidar_points: np.ndarray  # (Q, 3) returns on the true surface


def trajectory(length: float, step: float) -> np.ndarray:
    """(P, 4, 4) poses along x = s, y = 5 sin(2 pi s / 150), heading along the curve, z = 0."""
    s = np.arange(0.0, length + 1e-9, step)
    y = 5.0 * np.sin(2 * np.pi * s / 150.0)
    yaw = np.arctan2(5.0 * 2 * np.pi / 150.0 * np.cos(2 * np.pi * s / 150.0), 1.0)
    p = np.tile(np.eye(4), (len(s), 1, 1))
    p[:, 0, 0], p[:, 0, 1], p[:, 1, 0], p[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    p[:, 0, 3], p[:, 1, 3] = s, y
    return p


def rig(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """((6, 3, 3) intrinsics, (6, 4, 4) OpenCV camera -> ego) for images of width x height (cropped)."""
    full_h = height / (1.0 - CROP_TOP)
    ks, c2e = [], []
    for yaw_deg, x, y, z, hfov in MOUNTS:
        f = 0.5 * width / np.tan(np.deg2rad(hfov) / 2)
        ks.append([[f, 0.0, 0.5 * width], [0.0, f, PRINCIPAL_Y * full_h - (full_h - height)], [0.0, 0.0, 1.0]])
        yaw = np.deg2rad(yaw_deg)
        fwd, right = np.array([np.cos(yaw), np.sin(yaw), 0.0]), np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, np.cross(fwd, right), fwd, (x, y, z)
        c2e.append(m)
    return np.array(ks), np.stack(c2e)


def _truth(grid: SurfelGrid, poses: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z (N,), rgb (N, 3) in [0, 1], class (N,)) of the truth field."""
    xy = grid.means[:, :2].astype(np.float64)
    _, k = cKDTree(poses[:, :2, 3]).query(xy)
    rel = xy - poses[k, :2, 3]
    along = poses[:, 0, 3][k] + np.einsum("ni,ni->n", rel, poses[k, :2, 0])  # arc length, roughly
    lateral = np.einsum("ni,ni->n", rel, poses[k, :2, 1])
    cls = np.where(np.abs(lateral) < 5.2, 3, 4)
    lane = (np.abs(np.abs(lateral) - 3.5) < 0.08) | ((np.abs(lateral) < 0.08) & (np.mod(along, 9.0) < 3.0))
    cls = np.where(lane, 1, cls)
    base = np.array([[0.0, 0.0, 0.0], [0.9, 0.9, 0.85], [0.9, 0.6, 0.2], [0.35, 0.35, 0.37], [0.3, 0.5, 0.25],
                     [0.5, 0.4, 0.6]])
    rgb = np.clip(base[cls] + rng.normal(0.0, 0.04, (len(xy), 3)), 0.0, 1.0)
    z = 0.05 * np.sin(along / 20.0) + 0.02 * np.sin(lateral)
    return z, rgb, cls


@torch.no_grad()
def synthetic_road(length: float = 307.0, spacing: float = 0.05, radius: float = 7.0, width: int = 800,
                   height: int = 225, frame_step: float = 0.7, device: str | torch.device = "cpu", seed: int = 0,
                   cull: tuple[float, float, float] = (50.0, 1.0, 40.0)) -> SyntheticRoad:
    """The scene of the module docstring; images rendered on `device`, truth surfels culled as a recon view is."""
    rng = np.random.default_rng(seed)
    poses = trajectory(length, frame_step)
    grid = build_surfel_grid(poses, spacing, radius)
    z, rgb, cls = _truth(grid, poses, rng)
    n = grid.num_surfels
    f32 = dict(dtype=torch.float32, device=device)
    means = torch.as_tensor(np.concatenate([grid.means[:, :2], z[:, None]], 1), **f32)
    quats = torch.as_tensor(grid.quats, **f32)
    scales = torch.full((n, 2), 0.6 * spacing, **f32)
    opac = torch.full((n,), 0.99, **f32)
    feats = torch.as_tensor(np.concatenate([rgb, np.eye(6)[cls]], 1), **f32)
    ks, c2e = rig(width, height)
    c2w = np.einsum("pij,cjk->pcik", poses, c2e).reshape(-1, 4, 4)
    k_all = np.tile(ks, (len(poses), 1, 1))
    exposure = np.tile(np.arange(len(MOUNTS)), len(poses))
    # views with empty images first: the truth renders reuse their cameras and culling boxes
    blank = make_views(np.zeros((len(c2w), height, width, 3), np.uint8), np.zeros((len(c2w), height, width), np.uint8),
                       k_all, c2w, exposure, device)
    images, segs = blank.images, blank.segs
    xy = means[:, :2]
    for i in range(blank.num_views):
        idx = cull_view(xy, blank, i, *cull)
        out = render_surfels(means[idx], quats[idx], scales[idx], opac[idx], feats[idx], blank.camera(i, 0.1, 200.0))
        images[i] = (out.features[0, ..., :3].clamp(0, 1) * 255).round().to(torch.uint8)
        segs[i] = torch.where(out.alpha[0] > 0.5, out.features[0, ..., 3:].argmax(-1), 0).to(torch.uint8)
    pick = rng.choice(n, size=min(n, max(1000, n // 20)), replace=False)  # ~5 % of the cells carry a return
    lidar = np.concatenate([grid.means[pick, :2], (z[pick] + rng.normal(0.0, 0.02, len(pick)))[:, None]], 1)
    return SyntheticRoad(poses, blank, grid, z.astype(np.float32), lidar)
