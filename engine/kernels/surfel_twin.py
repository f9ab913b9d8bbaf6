"""Pure-torch twin of `render_surfels` (engine.kernels.surfel_raster): the same function, dense.

Used by the tests (values and gradients through torch autograd, float64) and as the
benchmark baseline. Per view it projects every surfel (the projection and pixel box of
engine.kernels.surfel_math, in torch), keeps the visible ones in ascending float32 centre
depth (stable, so ties keep ascending surfel index, as the warp sort does) and composites chunks of pixels against
them with cumulative products. With `pixel_block` set, each block of pixels only sees
the surfels whose pixel box overlaps it (the box covers every alpha >= 1/255, so the
result is unchanged); without it every visible surfel meets every pixel.
"""

from __future__ import annotations

import torch

from engine.kernels.surfel_api import RenderOutput, ViewBatch, check_surfels, finish_render, make_views
from engine.kernels.surfel_cameras import Cameras
from engine.kernels.surfel_math import ALPHA_MAX, ALPHA_MIN, GRAZE_COS, LOWPASS, QUAT_EPS, RHO3_MAX, T_MIN


def _quat_tangents(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    w, x, y, z = q.unbind(-1)
    r1 = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], dim=-1)
    r2 = torch.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], dim=-1)
    return r1, r2


def _project_splats(means, quats, scales, opacities, views: ViewBatch):
    """Twin of the projection: P (V, N, 3, 3) (differentiable), visible (V, N) bool, pixel rect (V, N, 4) int64.

    The rect (col0, row0, col1, row1) is inclusive and clamped to the image; culled entries are invalid.
    """
    qn = torch.nn.functional.normalize(quats, dim=-1, eps=QUAT_EPS)
    r1, r2 = _quat_tangents(qn)
    rot, t = views.w2c[:, None, :3, :3], views.w2c[:, None, :3, 3]
    tu = (rot @ (r1 * scales[:, :1])[None, :, :, None])[..., 0]
    tv = (rot @ (r2 * scales[:, 1:])[None, :, :, None])[..., 0]
    m = (rot @ means[None, :, :, None])[..., 0] + t
    P = torch.stack([tu, tv, m], dim=-1)  # (V, N, 3 rows, 3 cols)
    with torch.no_grad():
        visible, rect = _splat_pixel_rect(P.detach(), opacities.detach(), views)
    return P, visible, rect


def _homog_row(P: torch.Tensor, ortho: bool) -> torch.Tensor:
    if ortho:
        return torch.tensor([0.0, 0.0, 1.0], dtype=P.dtype, device=P.device).expand(P.shape[:-2] + (3,))
    return P[..., 2, :]


def _splat_pixel_rect(P, opacities, views: ViewBatch):
    mz = P[..., 2, 2]
    o = opacities[None].expand_as(mz)
    ok = (mz > views.near) & (mz < views.far) & (o * 255.0 > 1.0)
    r2 = 2.0 * torch.log((255.0 * o).clamp_min(1.0 + 1e-6))
    ok &= mz - torch.sqrt(r2 * (P[..., 2, 0] ** 2 + P[..., 2, 1] ** 2)) > views.near
    intr = views.intr[:, None, :]
    wr = _homog_row(P, views.ortho)
    m0 = intr[..., 0:1] * P[..., 0, :] + intr[..., 2:3] * wr
    m1 = intr[..., 1:2] * P[..., 1, :] + intr[..., 3:4] * wr
    ir2 = 1.0 / r2
    c22 = wr[..., 0] ** 2 + wr[..., 1] ** 2 - wr[..., 2] ** 2 * ir2
    c22 = torch.where(ok, c22, -torch.ones_like(c22))
    c00 = m0[..., 0] ** 2 + m0[..., 1] ** 2 - m0[..., 2] ** 2 * ir2
    c11 = m1[..., 0] ** 2 + m1[..., 1] ** 2 - m1[..., 2] ** 2 * ir2
    c02 = m0[..., 0] * wr[..., 0] + m0[..., 1] * wr[..., 1] - m0[..., 2] * wr[..., 2] * ir2
    c12 = m1[..., 0] * wr[..., 0] + m1[..., 1] * wr[..., 1] - m1[..., 2] * wr[..., 2] * ir2
    xc, yc = c02 / c22, c12 / c22
    hx = torch.sqrt((xc * xc - c00 / c22).clamp_min(0.0))
    hy = torch.sqrt((yc * yc - c11 / c22).clamp_min(0.0))
    wz = torch.where(ok, wr[..., 2], torch.ones_like(c22))
    pcx, pcy = m0[..., 2] / wz, m1[..., 2] / wz
    rl = torch.sqrt(r2 / LOWPASS)
    x0 = torch.minimum(xc - hx, pcx - rl) - 1.0
    x1 = torch.maximum(xc + hx, pcx + rl) + 1.0
    y0 = torch.minimum(yc - hy, pcy - rl) - 1.0
    y1 = torch.maximum(yc + hy, pcy + rl) + 1.0
    ok &= torch.isfinite(x0) & torch.isfinite(x1) & torch.isfinite(y0) & torch.isfinite(y1)
    w, h = views.width, views.height
    j0 = torch.ceil((x0 - 0.5).clamp(-1.0, w)).long().clamp_min(0)
    j1 = torch.floor((x1 - 0.5).clamp(-1.0, w)).long().clamp_max(w - 1)
    i0 = torch.ceil((y0 - 0.5).clamp(-1.0, h)).long().clamp_min(0)
    i1 = torch.floor((y1 - 0.5).clamp(-1.0, h)).long().clamp_max(h - 1)
    ok &= (j0 <= j1) & (i0 <= i1)
    return ok, torch.stack([j0, i0, j1, i1], dim=-1)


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
                    max_pairs: int = 1 << 21) -> RenderOutput:
    """Twin of engine.kernels.surfel_raster.render_surfels; returns the same RenderOutput.

    pixel_block: side of the pixel blocks that only see overlapping surfels (None: dense).
    max_pairs: pixel x surfel pairs per dense chunk (memory bound).
    """
    check_surfels(means, quats, scales, opacities, features)
    views = make_views(cameras, means.dtype, means.device)
    feat, dsum, alpha, median = _render_views(means, quats, scales, opacities, features, views, pixel_block,
                                              max_pairs)
    return finish_render(feat, dsum, alpha, median)
