"""Initial per-trip alignment of a multi-trip reconstruction by registering the trips' ground class maps.

The joint optimisation of engine.recon.pose refines a correction within the basin of the
rendered images' gradients: a few decimetres (the width of paint, the blur of a young
field). Inter-trip errors of GNSS / INS poses reach metres, so before it starts each trip's
segmentations are voted onto the initial surfel grid (every culled surfel centre projected
into each view of the trip; the class under it counts where the depth is in the loss range),
pooled into a class-fraction raster per trip, and each trip k >= 1 is registered to the
trips registered before it (trip 0 first) by an exhaustive search: yaw on a grid of
search_step_deg within +-search_deg about the trip's pivot, translation by FFT
cross-correlation within +-search_m. The score is the weighted class agreement over the
overlap (paint weighs more: it is what is sharp), and a shift is taken only with an overlap
of at least half the unshifted one. Periodic paint (dashes every few metres) scores aliases
nearly as well as the true shift, so the score pays prior_weight x (|t| / search_m)^2 for a
shift t, which picks the smallest of near-equal candidates. Raster and shifts in the reconstruction's local frame,
metres; rasters at `resolution` (rows along y, columns along x).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from engine.recon.pose import TripLayout
from engine.recon.views import ReconViews, cull_view

# votes of road classes 1 lane marking, 2 crosswalk, 3 road, 4 outside (mask and background carry no shape)
CLASSES = (1, 2, 3, 4)
WEIGHTS = np.array([4.0, 2.0, 1.0, 1.0])


def class_votes(xyz: torch.Tensor, views: ReconViews, view_ids, cull: tuple[float, float, float],
                depth_range: tuple[float, float]) -> torch.Tensor:
    """(N, 4) votes of CLASSES per surfel centre xyz (N, 3) from the views `view_ids`."""
    votes = torch.zeros((xyz.shape[0], len(CLASSES)), dtype=torch.float32, device=xyz.device)
    lut = torch.full((256,), -1, dtype=torch.int64, device=xyz.device)
    lut[list(CLASSES)] = torch.arange(len(CLASSES), device=xyz.device)
    for i in view_ids:
        idx = cull_view(xyz[:, :2], views, i, *cull)
        p = xyz[idx] @ views.world_to_cam[i, :3, :3].T + views.world_to_cam[i, :3, 3]
        z = p[:, 2]
        ok = (z > depth_range[0]) & (z < depth_range[1])
        uv = (p[:, :2] / z.clamp_min(1e-6)[:, None]) @ views.intrinsics[i, :2, :2].T + views.intrinsics[i, :2, 2]
        u, v = uv[:, 0].floor().long(), uv[:, 1].floor().long()
        ok &= (u >= 0) & (u < views.width) & (v >= 0) & (v < views.height)
        cls = lut[views.segs[i][v.clamp(0, views.height - 1), u.clamp(0, views.width - 1)].long()]
        ok &= cls >= 0
        votes.index_put_((idx[ok], cls[ok]), torch.ones_like(z[ok]), accumulate=True)
    return votes


def raster(xy: np.ndarray, votes: np.ndarray, lo: np.ndarray, shape: tuple[int, int], resolution: float) -> np.ndarray:
    """(4, H, W) class fractions of the votes pooled into cells of `resolution` from `lo`; 0 where unobserved."""
    ix = np.clip(((xy - lo) / resolution).astype(np.int64), 0, [shape[1] - 1, shape[0] - 1])
    flat = ix[:, 1] * shape[1] + ix[:, 0]
    out = np.zeros((len(CLASSES), shape[0] * shape[1]), np.float64)
    for c in range(len(CLASSES)):
        np.add.at(out[c], flat, votes[:, c])
    total = out.sum(0)
    out[:, total > 0] /= total[total > 0]
    return out.reshape(len(CLASSES), *shape)


def _rotate(r: np.ndarray, pivot_px: np.ndarray, yaw: float, shift: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Rotate every channel by yaw (counter-clockwise in the xy frame) about pivot_px (col, row), then shift
    by (dx, dy) cells."""
    # columns are x and rows y: cv2's angle turns (col, row) clockwise in the xy sense, hence -yaw
    m = cv2.getRotationMatrix2D((float(pivot_px[0]), float(pivot_px[1])), -np.degrees(yaw), 1.0)
    m[:, 2] += shift
    return np.stack([cv2.warpAffine(c.astype(np.float32), m, (r.shape[2], r.shape[1]), flags=cv2.INTER_LINEAR)
                     for c in r]).astype(np.float64)


def _correlate(a: np.ndarray, b: np.ndarray, pad: int) -> np.ndarray:
    """(2 pad + 1, 2 pad + 1) sum_x a(x) b(x - t) for shifts t = (dy, dx) in [-pad, pad] (cells), summed over channels."""
    h, w = a.shape[-2:]
    fh, fw = h + pad, w + pad
    fa, fb = np.fft.rfft2(a, (fh, fw)), np.fft.rfft2(b, (fh, fw))
    full = np.fft.irfft2((fa * np.conj(fb)).sum(0) if a.ndim == 3 else fa * np.conj(fb), (fh, fw))
    rows = np.r_[fh - pad : fh, 0 : pad + 1]
    cols = np.r_[fw - pad : fw, 0 : pad + 1]
    return full[np.ix_(rows, cols)]


PRIOR_WEIGHT = 0.05  # score units (class agreement, paint weighed 4) at a shift of search_m


def register(ref: np.ndarray, trip: np.ndarray, pivot_px: np.ndarray, search_cells: int, yaws: np.ndarray
             ) -> tuple[float, float, float, float]:
    """(dx cells, dy cells, yaw rad, score) moving `trip` onto `ref` (both (4, H, W) fractions)."""
    t = np.arange(-search_cells, search_cells + 1) / max(search_cells, 1)
    prior = PRIOR_WEIGHT * (t[:, None] ** 2 + t[None, :] ** 2)
    m_ref = (ref.sum(0) > 0).astype(np.float64)
    w = WEIGHTS[:, None, None]
    base = float((m_ref * (trip.sum(0) > 0)).sum())  # the unshifted overlap
    best = (0.0, 0.0, 0.0, -np.inf)
    for yaw in yaws:
        q = _rotate(trip, pivot_px, yaw)
        m_q = (q.sum(0) > 1e-6).astype(np.float64)
        agree = _correlate(ref * w, q, search_cells)
        overlap = _correlate(m_ref, m_q, search_cells)
        score = np.where(overlap >= max(0.5 * base, 1.0), agree / np.maximum(overlap, 1e-9) - prior, -np.inf)
        k = np.unravel_index(np.argmax(score), score.shape)
        if score[k] > best[3]:
            dy, dx = (k[a] - search_cells + _vertex(score, k, a) for a in (0, 1))
            best = (float(dx), float(dy), float(yaw), float(score[k]))
    return best


def _vertex(score: np.ndarray, k: tuple, axis: int) -> float:
    """Sub-cell offset of the peak along an axis: the vertex of the parabola through it and its neighbours."""
    lo, hi = list(k), list(k)
    lo[axis] -= 1
    hi[axis] += 1
    if lo[axis] < 0 or hi[axis] >= score.shape[axis]:
        return 0.0
    a, b, c = score[tuple(lo)], score[k], score[tuple(hi)]
    den = a - 2 * b + c
    if not np.isfinite(den) or den >= 0:
        return 0.0
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))


def register_trips(xyz: torch.Tensor, views: ReconViews, layout: TripLayout, cull: tuple[float, float, float],
                   depth_range: tuple[float, float], resolution: float = 0.2, search_m: float = 3.0,
                   search_deg: float = 2.0, search_step_deg: float = 0.25) -> np.ndarray:
    """(T, 4) initial (dx, dy, yaw, dz = 0) per trip; trip 0 stays at zero (see the module docstring)."""
    xy = xyz[:, :2].detach().cpu().numpy().astype(np.float64)
    lo = xy.min(0) - search_m
    shape = (int(np.ceil((xy[:, 1].max() + search_m - lo[1]) / resolution)) + 1,
             int(np.ceil((xy[:, 0].max() + search_m - lo[0]) / resolution)) + 1)
    view_trip = np.asarray(layout.view_trip)
    rasters = [raster(xy, class_votes(xyz, views, np.nonzero(view_trip == k)[0].tolist(), cull, depth_range)
                      .cpu().numpy(), lo, shape, resolution) for k in range(layout.num_trips)]
    out = np.zeros((layout.num_trips, 4))
    ref = rasters[0].copy()
    yaws = np.deg2rad(np.arange(-search_deg, search_deg + 1e-9, search_step_deg))
    yaws = yaws[np.argsort(np.abs(yaws), kind="stable")]  # ties go to the smaller rotation
    cells = int(round(search_m / resolution))
    for k in range(1, layout.num_trips):
        pivot_px = (np.asarray(layout.pivots[k]) - lo) / resolution
        dx, dy, yaw, _ = register(ref, rasters[k], pivot_px, cells, yaws)
        out[k] = [dx * resolution, dy * resolution, yaw, 0.0]
        ref = ref + _rotate(rasters[k], pivot_px, yaw, (dx, dy))  # later trips register to every trip placed so far
        total = ref.sum(0)
        ref[:, total > 0] /= total[total > 0]
    return out
