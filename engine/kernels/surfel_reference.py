"""Pure-torch twin of `render_surfels`: the same function, dense over pixels x surfels.

Used by the tests (values and gradients through torch autograd, float64) and as the
benchmark baseline. Per view it projects every surfel (engine.kernels.surfel_project
twin), keeps the visible ones in ascending float32 centre depth (stable, so ties keep
ascending surfel index, as the warp sort does) and composites chunks of pixels against
them with cumulative products. With `pixel_block` set, each block of pixels only sees
the surfels whose pixel box overlaps it (the box covers every alpha >= 1/255, so the
result is unchanged); without it every visible surfel meets every pixel.
"""

from __future__ import annotations

import torch

from engine.kernels.surfel_cameras import Cameras
from engine.kernels.surfel_project import (
    ALPHA_MAX,
    ALPHA_MIN,
    GRAZE_COS,
    LOWPASS,
    RHO3_MAX,
    T_MIN,
    ViewBatch,
    _project_splats,
)


def _composite(P, o, f, K, ortho: bool, x, y):
    """Pixels (Pn,) against depth-sorted splats P (M, 3, 3) -> feat (Pn, C), depth sum, alpha, median."""
    npx = x.shape[0]
    if P.shape[0] == 0:
        zeros = x.new_zeros(npx)
        return x.new_zeros((npx, f.shape[1])), zeros, zeros, zeros
    if ortho:
        wr = torch.zeros_like(P[:, 2, :])
        wr[:, 2] = 1.0
    else:
        wr = P[:, 2, :]
    a = K[0] * P[None, :, 0, :] + (K[2] - x)[:, None, None] * wr[None]
    b = K[1] * P[None, :, 1, :] + (K[3] - y)[:, None, None] * wr[None]
    c = torch.cross(a, b, dim=-1)
    q3 = c[..., 0] ** 2 + c[..., 1] ** 2
    w2 = c[..., 2] ** 2
    # grazing rays: cw = fx fy (t_u x t_v) . d must exceed GRAZE_COS fx fy |t_u x t_v| |d|
    n2 = torch.cross(P[:, :, 0], P[:, :, 1], dim=-1).pow(2).sum(-1)
    graze = (GRAZE_COS * K[0] * K[1]) ** 2 * n2
    d2 = torch.ones_like(x) if ortho else ((x - K[2]) / K[0]) ** 2 + ((y - K[3]) / K[1]) ** 2 + 1.0
    valid3 = (w2 > graze[None] * d2[:, None]) & (w2 * RHO3_MAX > q3)
    rho3 = torch.where(valid3, q3 / torch.where(valid3, w2, torch.ones_like(w2)), torch.full_like(q3, RHO3_MAX))
    dx = x[:, None] - (K[0] * P[:, 0, 2] / wr[:, 2] + K[2])[None]
    dy = y[:, None] - (K[1] * P[:, 1, 2] / wr[:, 2] + K[3])[None]
    rho2 = LOWPASS * (dx * dx + dy * dy)
    use3 = (rho3 < RHO3_MAX) & (rho3 <= rho2)
    rho = torch.where(use3, rho3, rho2)
    cz = torch.where(use3, c[..., 2], torch.ones_like(w2))
    depth = torch.where(use3, (P[None, :, 2, :] * c).sum(-1) / cz, P[None, :, 2, 2].expand_as(rho))
    alpha = torch.clamp_max(o[None] * torch.exp(-0.5 * rho), ALPHA_MAX)
    alpha = torch.where(alpha >= ALPHA_MIN, alpha, torch.zeros_like(alpha))
    t_incl = torch.cumprod(1.0 - alpha, dim=1)
    keep = (t_incl >= T_MIN).detach()  # the pixel stops before the surfel that would drop T below T_MIN
    alpha = alpha * keep
    t_incl = torch.cumprod(1.0 - alpha, dim=1)
    t_before = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], dim=1)
    w = alpha * t_before
    with torch.no_grad():
        crossing = (alpha >= ALPHA_MIN) & (t_before > 0.5) & (t_incl <= 0.5)
        median = (depth * crossing).sum(1)
    return w @ f, (w * depth).sum(1), w.sum(1), median


def _pixel_chunks(views: ViewBatch, rect, pixel_block: int | None, num_visible: int, max_pairs: int):
    """Yield (flat pixel indices, row coords, col coords, splat selection or None)."""
    H, W = views.height, views.width
    dev = rect.device
    if pixel_block is None:
        rows_per = max(1, max_pairs // max(1, num_visible * W))
        for r0 in range(0, H, rows_per):
            rows = torch.arange(r0, min(H, r0 + rows_per), device=dev)
            rr, cc = torch.meshgrid(rows, torch.arange(W, device=dev), indexing="ij")
            yield (rr * W + cc).reshape(-1), rr.reshape(-1), cc.reshape(-1), None
        return
    for r0 in range(0, H, pixel_block):
        for c0 in range(0, W, pixel_block):
            r1, c1 = min(H, r0 + pixel_block) - 1, min(W, c0 + pixel_block) - 1
            sel = (rect[:, 0] <= c1) & (rect[:, 2] >= c0) & (rect[:, 1] <= r1) & (rect[:, 3] >= r0)
            rr, cc = torch.meshgrid(torch.arange(r0, r1 + 1, device=dev), torch.arange(c0, c1 + 1, device=dev),
                                    indexing="ij")
            yield (rr * W + cc).reshape(-1), rr.reshape(-1), cc.reshape(-1), sel


def _render_views(means, quats, scales, opacities, features, views: ViewBatch, pixel_block, max_pairs):
    P_all, visible, rect_all = _project_splats(means, quats, scales, opacities, views)
    H, W, C = views.height, views.width, features.shape[1]
    outs = []
    for v in range(views.num_views):
        idx = torch.nonzero(visible[v]).reshape(-1)
        order = torch.sort(P_all[v, idx, 2, 2].detach().float(), stable=True).indices
        idx = idx[order]
        P, o, f, rect = P_all[v, idx], opacities[idx], features[idx], rect_all[v, idx]
        K = views.intr[v]
        parts = []
        for flat, rr, cc, sel in _pixel_chunks(views, rect, pixel_block, int(idx.numel()), max_pairs):
            x = cc.to(means.dtype) + 0.5
            y = rr.to(means.dtype) + 0.5
            Ps, os_, fs = (P, o, f) if sel is None else (P[sel], o[sel], f[sel])
            parts.append((flat, _composite(Ps, os_, fs, K, views.ortho, x, y)))
        flat = torch.cat([p[0] for p in parts])
        vals = [torch.cat([p[1][i] for p in parts]) for i in range(4)]
        feat = means.new_zeros((H * W, C)).index_copy(0, flat, vals[0])
        rest = [means.new_zeros(H * W).index_copy(0, flat, t) for t in vals[1:]]
        outs.append((feat.reshape(H, W, C), *(t.reshape(H, W) for t in rest)))
    return tuple(torch.stack([o[i] for o in outs]) for i in range(4))


def _render_surfels(means, quats, scales, opacities, features, cameras: Cameras, *, pixel_block: int | None = None,
                    max_pairs: int = 1 << 21):
    """Twin of engine.kernels.surfel_raster.render_surfels; returns the same RenderOutput.

    pixel_block: side of the pixel blocks that only see overlapping surfels (None: dense).
    max_pairs: pixel x surfel pairs per dense chunk (memory bound).
    """
    from engine.kernels.surfel_raster import check_surfels, finish_render, make_views

    check_surfels(means, quats, scales, opacities, features)
    views = make_views(cameras, means.dtype, means.device)
    feat, dsum, alpha, median = _render_views(means, quats, scales, opacities, features, views, pixel_block,
                                              max_pairs)
    return finish_render(feat, dsum, alpha, median)
