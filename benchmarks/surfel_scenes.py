"""The surfel renderer's benchmark scenes (scripts/bench_surfel.py, profile_surfel.py, bench_gsplat.py).

- perspective_scene: one 800 x 225 pinhole view (fx = fy = 633, the upper half of an 800 x 450
  nuScenes-like image cropped away, camera 1.5 m above the road looking ahead) of ~1.8 M
  surfels: a 0.05 m road meshgrid patch in front of the camera (~20 k visible) plus surfels
  behind the camera, beyond the far plane and beside the view (culled).
- bev_scene: the 1360 x 760 orthographic BEV at 0.05 m/px (60 x 30 m plus 80 px per side) of a
  14 m wide, 320 m long road band at 0.05 m (1.8 M surfels, ~380 k inside the view).
SMALL shrinks both for a CPU. Surfel parameters as engine.kernels.surfel_math; opacities in
[0.5, 0.99] (below every renderer's alpha clamp), scales 0.6 x spacing (RoGS's initial size).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from engine.kernels.surfel_cameras import OrthoCameras, PerspectiveCameras
from mapping.conventions import PSEUDO_LABEL_PAD_PX, BevGrid, pseudo_label_grid

FULL = dict(width=800, height=225, f=633.0, spacing=0.05, total=1_800_000, patch=(3.5, 11.5, 3.5),
            bev_grid=pseudo_label_grid().padded(PSEUDO_LABEL_PAD_PX), band=(160.0, 7.0))
SMALL = dict(width=200, height=56, f=158.0, spacing=0.2, total=60_000, patch=(3.5, 11.5, 3.5),
             bev_grid=BevGrid((-34.0, 34.0), (-19.0, 19.0), 0.2), band=(80.0, 7.0))



def _surfels(xy, z, rng, spacing, channels, device):
    n = len(xy)
    means = np.column_stack([xy, z]).astype(np.float32)
    quats = np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (n, 1)) + rng.normal(0, 0.03, (n, 4)).astype(np.float32)
    scales = (0.6 * spacing * rng.uniform(0.8, 1.2, (n, 2))).astype(np.float32)  # RoGS init 0.6 x spacing
    opac = rng.uniform(0.5, 0.99, n).astype(np.float32)
    feats = rng.uniform(0.0, 1.0, (n, channels)).astype(np.float32)
    return [torch.from_numpy(a).to(device) for a in (means, quats, scales, opac, feats)]


def _grid(x0, x1, y0, y1, s):
    gx, gy = np.meshgrid(np.arange(x0, x1, s), np.arange(y0, y1, s), indexing="ij")
    return np.column_stack([gx.ravel(), gy.ravel()])


def perspective_scene(cfg, channels, device, seed=0):
    """Camera 1.5 m above the world origin looking along +x; road patch in front, the rest culled."""
    rng = np.random.default_rng(seed)
    s = cfg["spacing"]
    x0, x1, half = cfg["patch"]
    patch = _grid(x0, x1, -half, half, s)
    rest = cfg["total"] - len(patch)
    behind = _grid(-1.0 - rest * 0.7 * s * s / 14.0, -1.0, -7.0, 7.0, s)[: int(0.7 * rest)]
    far = _grid(90.0, 90.0 + rest * 0.2 * s * s / 14.0 + 1.0, -7.0, 7.0, s)[: int(0.2 * rest)]
    side_n = rest - len(behind) - len(far)  # in front but beside the view: full projection, then culled
    side_y = rng.choice([-1, 1], side_n) * rng.uniform(40.0, 60.0, side_n)
    side = np.column_stack([rng.uniform(4.0, 40.0, side_n), side_y])
    xy = np.concatenate([patch, behind, far, side])
    params = _surfels(xy, rng.normal(0.0, 0.01, len(xy)), rng, s, channels, device)
    f, w, h = cfg["f"], cfg["width"], cfg["height"]
    k = np.array([[f, 0.0, w / 2], [0.0, f, 0.0], [0.0, 0.0, 1.0]])
    c2w = np.eye(4)
    c2w[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV axes in the world
    c2w[:3, 3] = [0.0, 0.0, 1.5]
    cams = PerspectiveCameras.from_cam_to_world(k[None], c2w[None], w, h, near=0.5, far=80.0, device=device)
    return params, cams


def bev_scene(cfg, channels, device, seed=0):
    rng = np.random.default_rng(seed)
    s = cfg["spacing"]
    half_len, half_w = cfg["band"]
    xy = _grid(-half_len, half_len, -half_w, half_w, s)
    params = _surfels(xy, rng.normal(0.0, 0.01, len(xy)), rng, s, channels, device)
    cams = OrthoCameras.bev(np.eye(4), cfg["bev_grid"], camera_height=50.0, device=device)
    return params, cams


def crop_rows(cams, rows: int):
    """The same view restricted to its middle `rows` rows (for the scaled twin timing)."""
    r0 = (cams.height - rows) // 2
    shift = torch.eye(4, dtype=cams.world_to_cam.dtype, device=cams.world_to_cam.device)
    # ortho: pixel y = Y / mpp + H / 2; a new height h' with centre at the band's centre
    shift[1, 3] = -((r0 + rows / 2) - cams.height / 2) * cams.metres_per_pixel
    return replace(cams, world_to_cam=shift @ cams.world_to_cam, height=rows)


def _cotangents(out, seed=0):
    g = torch.Generator(device="cpu").manual_seed(seed)
    names = ("features", "depth", "alpha")
    return {n: torch.randn(getattr(out, n).shape, generator=g).to(getattr(out, n)) for n in names}


def fwd_bwd(render, params, cams, cot, **kw):
    """Forward, then backward of the given cotangents of features, depth and alpha (the renderer's cost)."""
    ps = [p.detach().requires_grad_(True) for p in params]
    out = render(*ps, cams, **kw)
    torch.autograd.backward([getattr(out, n) for n in cot], list(cot.values()))
    return ps


def fwd_loss_bwd(render, params, cams, cot, **kw):
    """Forward, the linear loss sum(output * cotangent) and its backward (adds ~20 small torch ops)."""
    ps = [p.detach().requires_grad_(True) for p in params]
    out = render(*ps, cams, **kw)
    loss = sum((getattr(out, n) * c).sum() for n, c in cot.items())
    loss.backward()
    return ps
