"""Differentiable rendering of flat Gaussian surfels into perspective and orthographic views.

`render_surfels` is the public entry: it validates, bins the surfels into 16 x 16 tiles
(engine.kernels.surfel_project) and composites front to back per pixel with warp kernels;
a hand-written backward kernel walks each pixel's list back to front. `_render_surfels`
(engine.kernels.surfel_reference) is its pure-torch twin.

Conventions: surfel parameters and splat evaluation as in engine.kernels.surfel_project
(quaternions w, x, y, z; linear scales; opacities in [0, 1]); cameras as in
engine.kernels.surfel_cameras. Outputs are channel-last, (V, H, W[, C]), row i / column j
is the pixel centred at (j + 0.5, i + 0.5). Compositing over a zero background:
  features = sum_i w_i f_i,  w_i = alpha_i prod_{j<i} (1 - alpha_j),  alpha = sum_i w_i,
  depth = sum_i w_i z_i / alpha (0 where alpha == 0), z_i the camera-z depth of the hit,
in ascending centre depth (ties: ascending surfel index); a pixel stops before the surfel
that would bring its transmittance below 1e-4. median_depth is the z_i at which the
transmittance first drops to <= 0.5 (0 if it never does) and carries no gradient.
"""

# no `from __future__ import annotations`: warp evaluates kernel annotations against closures

import functools
from dataclasses import dataclass

import torch
import warp as wp
from torch.autograd.function import once_differentiable

from engine.kernels.device import on_torch_stream, warp_device
from engine.kernels.surfel_cameras import Cameras, OrthoCameras, PerspectiveCameras
from engine.kernels.surfel_project import (
    ALPHA_MIN,
    T_MIN,
    TILE,
    Binning,
    ViewBatch,
    bin_splats,
    project_splats_bwd,
    splat_funcs,
    wp_float,
    wp_view,
)

MAX_TILE_IDS = 2**31 - 1  # tile id must fit the upper half of an int64 sort key


@dataclass(frozen=True)
class RenderOutput:
    """Per-pixel render of V views."""

    features: torch.Tensor  # (V, H, W, C) composited features over a zero background
    depth: torch.Tensor  # (V, H, W) expected depth in metres (camera z), 0 where alpha == 0
    alpha: torch.Tensor  # (V, H, W) accumulated opacity, 1 - final transmittance
    median_depth: torch.Tensor  # (V, H, W) depth where transmittance first drops to <= 0.5; no gradient


@functools.cache
def _raster_kernels(C: int, F):
    vecC = wp.types.vector(C, F)
    vec4 = wp.types.vector(4, F)
    mat33 = wp.types.matrix((3, 3), F)
    fn = splat_funcs(F)
    aux_t = fn["aux_t"]
    eval_splat, eval_splat_bwd, ray_norm_sq = fn["eval_splat"], fn["eval_splat_bwd"], fn["ray_norm_sq"]
    module = f"surfel_raster_c{C}_{F.__name__}"
    tile_px = TILE * TILE

    @wp.func
    def pixel_of(tid: int, width: int, height: int, tiles_x: int, tiles_per_view: int) -> wp.vec4i:
        """(view, global tile, column, row) of a thread; threads of one tile are one CUDA block."""
        local = tid % tile_px
        tile_g = tid // tile_px
        v = tile_g // tiles_per_view
        tile = tile_g - v * tiles_per_view
        ty = tile // tiles_x
        return wp.vec4i(v, tile_g, (tile - ty * tiles_x) * TILE + local % TILE, ty * TILE + local // TILE)

    @wp.kernel(enable_backward=False, module=module)
    def rasterize_splats_fwd_kernel(
        ranges: wp.array2d(dtype=wp.int32), values: wp.array(dtype=wp.int32), splat_P: wp.array(dtype=mat33),
        splat_aux: wp.array(dtype=aux_t), splat_id: wp.array(dtype=wp.int32), features: wp.array(dtype=vecC),
        intr: wp.array(dtype=vec4), ortho: int, width: int, height: int, tiles_x: int, tiles_per_view: int,
        out_feat: wp.array(dtype=vecC), out_depth: wp.array(dtype=F), out_T: wp.array(dtype=F),
        out_last: wp.array(dtype=wp.int32), out_median: wp.array(dtype=F), out_alpha: wp.array(dtype=F),
    ):
        p = pixel_of(wp.tid(), width, height, tiles_x, tiles_per_view)
        if p[2] >= width or p[3] >= height:
            return
        pix = (p[0] * height + p[3]) * width + p[2]
        x = F(p[2]) + F(0.5)
        y = F(p[3]) + F(0.5)
        K = intr[p[0]]
        d2 = ray_norm_sq(K, ortho, x, y)
        start = ranges[p[1], 0]
        end = ranges[p[1], 1]
        T = F(1.0)
        feat = vecC()
        dsum = F(0.0)
        asum = F(0.0)  # sum of weights: 1 - T without the cancellation of 1 - T for small alpha
        median = F(0.0)
        last = int(0)
        for k in range(start, end):
            slot = values[k]
            alpha, g, depth, use3 = eval_splat(splat_P[slot], splat_aux[slot], K, ortho, x, y, d2)
            if alpha < F(ALPHA_MIN):
                continue
            t_next = T * (F(1.0) - alpha)
            if t_next < F(T_MIN):
                break
            w = alpha * T
            feat += w * features[splat_id[slot]]
            dsum += w * depth
            asum += w
            if T > F(0.5) and t_next <= F(0.5):
                median = depth
            T = t_next
            last = k - start + 1
        out_feat[pix] = feat
        out_depth[pix] = dsum
        out_T[pix] = T
        out_last[pix] = last
        out_median[pix] = median
        out_alpha[pix] = asum

    @wp.kernel(enable_backward=False, module=module)
    def rasterize_splats_bwd_kernel(
        ranges: wp.array2d(dtype=wp.int32), values: wp.array(dtype=wp.int32), splat_P: wp.array(dtype=mat33),
        splat_aux: wp.array(dtype=aux_t), splat_id: wp.array(dtype=wp.int32), features: wp.array(dtype=vecC),
        intr: wp.array(dtype=vec4), ortho: int, width: int, height: int, tiles_x: int, tiles_per_view: int,
        out_T: wp.array(dtype=F), out_last: wp.array(dtype=wp.int32), grad_feat_out: wp.array(dtype=vecC),
        grad_depth_out: wp.array(dtype=F), grad_T_out: wp.array(dtype=F),
        grad_P: wp.array2d(dtype=F), grad_opacities: wp.array(dtype=F), grad_features: wp.array(dtype=vecC),
    ):
        p = pixel_of(wp.tid(), width, height, tiles_x, tiles_per_view)
        if p[2] >= width or p[3] >= height:
            return
        pix = (p[0] * height + p[3]) * width + p[2]
        last = out_last[pix]
        if last == 0:
            return
        x = F(p[2]) + F(0.5)
        y = F(p[3]) + F(0.5)
        K = intr[p[0]]
        d2 = ray_norm_sq(K, ortho, x, y)
        start = ranges[p[1], 0]
        g_feat = grad_feat_out[pix]
        g_depth = grad_depth_out[pix]
        t_final = out_T[pix]
        tail = grad_T_out[pix] * t_final  # d t_final / d alpha_i = -t_final / (1 - alpha_i)
        T = t_final
        later = F(0.0)  # sum over later contributors j of w_j (g_feat . f_j + g_depth z_j)
        for kk in range(last):
            k = start + last - 1 - kk
            slot = values[k]
            P = splat_P[slot]
            aux = splat_aux[slot]
            alpha, g, depth, use3 = eval_splat(P, aux, K, ortho, x, y, d2)
            if alpha < F(ALPHA_MIN):
                continue
            one_minus = F(1.0) - alpha
            T = T / one_minus  # transmittance in front of this surfel
            sid = splat_id[slot]
            w = alpha * T
            own = wp.dot(g_feat, features[sid]) + g_depth * depth
            g_alpha = T * own - (later + tail) / one_minus
            later += w * own
            wp.atomic_add(grad_features, sid, w * g_feat)
            gP, g_o = eval_splat_bwd(P, aux[0], aux[1], K, ortho, x, y, d2, g_alpha, w * g_depth)
            wp.atomic_add(grad_opacities, sid, g_o)
            # the low-pass branch only touches the centre column: 3 atomics instead of 9
            if use3 != 0:
                for r in range(3):
                    wp.atomic_add(grad_P, slot, 3 * r, gP[r, 0])
                    wp.atomic_add(grad_P, slot, 3 * r + 1, gP[r, 1])
            for r in range(3):
                wp.atomic_add(grad_P, slot, 3 * r + 2, gP[r, 2])

    return {"fwd": rasterize_splats_fwd_kernel, "bwd": rasterize_splats_bwd_kernel,
            "types": (vecC, aux_t, vec4, mat33)}


def _raster_common(features, views: ViewBatch, b: Binning, types):
    vecC, aux_t, vec4, mat33 = types
    return [wp_view(b.ranges), wp_view(b.values), wp_view(b.splat_P, mat33), wp_view(b.splat_aux, aux_t),
            wp_view(b.splat_id),
            wp_view(features, vecC), wp_view(views.intr, vec4), int(views.ortho), views.width, views.height,
            views.tiles_x, views.tiles_per_view]


def rasterize_splats_fwd(features, views: ViewBatch, binning: Binning):
    """(features (V,H,W,C), depth sum (V,H,W), alpha, final T, last contributor count (int32), median depth)."""
    C = features.shape[1]
    k = _raster_kernels(C, wp_float(features.dtype))
    V, H, W = views.num_views, views.height, views.width
    opts = dict(dtype=features.dtype, device=features.device)
    feat = torch.empty((V, H, W, C), **opts)
    dsum, T, median, alpha = (torch.empty((V, H, W), **opts) for _ in range(4))
    last = torch.empty((V, H, W), dtype=torch.int32, device=features.device)
    device = warp_device(features)
    with on_torch_stream(device):
        wp.launch(k["fwd"], dim=V * views.tiles_per_view * TILE * TILE, block_dim=TILE * TILE, device=device,
                  inputs=[*_raster_common(features, views, binning, k["types"]),
                          wp_view(feat.view(-1, C), k["types"][0]),
                          wp_view(dsum.view(-1)), wp_view(T.view(-1)), wp_view(last.view(-1)), wp_view(median.view(-1)),
                          wp_view(alpha.view(-1))])
    return feat, dsum, alpha, T, last, median


def rasterize_splats_bwd(features, views, binning, T, last, g_feat, g_dsum, g_T):
    """(dL/dP per slot (K, 3, 3), dL/dopacities (N,), dL/dfeatures (N, C)) from the output gradients."""
    C = features.shape[1]
    k = _raster_kernels(C, wp_float(features.dtype))
    grad_P = torch.zeros((binning.num_keys, 3, 3), dtype=features.dtype, device=features.device)
    grad_o = torch.zeros(features.shape[0], dtype=features.dtype, device=features.device)
    grad_f = torch.zeros_like(features)
    if binning.num_keys == 0:
        return grad_P, grad_o, grad_f
    device = warp_device(features)
    vecC = k["types"][0]
    with on_torch_stream(device):
        wp.launch(k["bwd"], dim=views.num_views * views.tiles_per_view * TILE * TILE, block_dim=TILE * TILE,
                  device=device, inputs=[
                      *_raster_common(features, views, binning, k["types"]), wp_view(T.view(-1)),
                      wp_view(last.view(-1)),
                      wp_view(g_feat.view(-1, C), vecC), wp_view(g_dsum.view(-1)), wp_view(g_T.view(-1)),
                      wp_view(grad_P.view(-1, 9)), wp_view(grad_o),
                      wp_view(grad_f, vecC)])
    return grad_P, grad_o, grad_f


class _RenderSplats(torch.autograd.Function):
    """(means, quats, scales, opacities, features) -> (features, depth sum, alpha, median depth).

    alpha = sum of weights = 1 - final transmittance; its gradient enters the backward as -dL/dT.
    """

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, features, views: ViewBatch):
        ctx.empty = means.shape[0] == 0
        if ctx.empty:  # nothing to bin (and warp cannot view empty tensors of odd strides)
            shape = (views.num_views, views.height, views.width)
            ctx.mark_non_differentiable(median := means.new_zeros(shape))
            ctx.shapes = [t.shape for t in (means, quats, scales, opacities, features)]
            return means.new_zeros(shape + (features.shape[1],)), means.new_zeros(shape), means.new_zeros(shape), median
        binning = bin_splats(means, quats, scales, opacities, views)
        feat, dsum, alpha, T, last, median = rasterize_splats_fwd(features, views, binning)
        ctx.views, ctx.binning, ctx.last, ctx.T = views, binning, last, T
        ctx.save_for_backward(means, quats, scales, features)
        ctx.mark_non_differentiable(median)
        return feat, dsum, alpha, median

    @staticmethod
    @once_differentiable
    def backward(ctx, g_feat, g_dsum, g_alpha, _g_median):
        if ctx.empty:
            return (*(g_feat.new_zeros(shape) for shape in ctx.shapes), None)
        means, quats, scales, features = ctx.saved_tensors
        views, binning = ctx.views, ctx.binning
        grad_P, grad_o, grad_f = rasterize_splats_bwd(
            features, views, binning, ctx.T, ctx.last, g_feat.contiguous(), g_dsum.contiguous(), -g_alpha)
        grad_means, grad_quats, grad_scales = torch.zeros_like(means), torch.zeros_like(quats), torch.zeros_like(scales)
        project_splats_bwd(grad_P, quats, scales, views, binning, grad_means, grad_quats, grad_scales)
        return grad_means, grad_quats, grad_scales, grad_o, grad_f, None


def make_views(cameras: Cameras, dtype: torch.dtype, device) -> ViewBatch:
    if isinstance(cameras, PerspectiveCameras):
        ortho = False
    elif isinstance(cameras, OrthoCameras):
        ortho = True
    else:
        raise TypeError(f"cameras must be PerspectiveCameras or OrthoCameras, got {type(cameras).__name__}")
    w2c, intr = cameras.view_params(dtype, device)
    views = ViewBatch(w2c, intr, ortho, int(cameras.width), int(cameras.height), float(cameras.near),
                      float(cameras.far))
    if views.num_views * views.tiles_per_view > MAX_TILE_IDS:
        raise ValueError(f"cameras: {views.num_views} views of {views.tiles_per_view} tiles exceed the sort key")
    return views


def check_surfels(means, quats, scales, opacities, features) -> None:
    """Shapes, dtypes and devices of the surfel tensors (ValueError / TypeError naming the argument)."""
    args = {"means": means, "quats": quats, "scales": scales, "opacities": opacities, "features": features}
    for name, t in args.items():
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"means must be (N, 3), got {tuple(means.shape)}")
    n = means.shape[0]
    for name, shape in (("quats", (n, 4)), ("scales", (n, 2)), ("opacities", (n,))):
        if tuple(args[name].shape) != shape:
            raise ValueError(f"{name} must be {shape} for N={n} surfels, got {tuple(args[name].shape)}")
    if features.ndim != 2 or features.shape[0] != n or features.shape[1] < 1:
        raise ValueError(f"features must be (N={n}, C>=1), got {tuple(features.shape)}")
    if means.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"means must be float32 or float64, got {means.dtype}")
    for name, t in args.items():
        if t.dtype != means.dtype:
            raise TypeError(f"{name} must have the dtype of means ({means.dtype}), got {t.dtype}")
        if t.device != means.device:
            raise ValueError(f"{name} must be on the device of means ({means.device}), got {t.device}")


def finish_render(feat, dsum, alpha, median) -> RenderOutput:
    # alpha is 0 or at least 1/255 (the first contributor has T = 1), so the threshold is exact
    covered = alpha > 0.5 * ALPHA_MIN
    depth = torch.where(covered, dsum / torch.where(covered, alpha, torch.ones_like(alpha)), torch.zeros_like(dsum))
    return RenderOutput(feat, depth, alpha, median)


def render_surfels(means, quats, scales, opacities, features, cameras: Cameras) -> RenderOutput:
    """Render N surfels into every view of `cameras` (see the module docstring for the function).

    means (N, 3), quats (N, 4) wxyz, scales (N, 2) linear, opacities (N,), features (N, C):
    one float dtype and device; gradients flow to all five. Runs on the tensors' device and
    torch's current stream; the only host sync reads the number of tile keys.
    """
    check_surfels(means, quats, scales, opacities, features)
    views = make_views(cameras, means.dtype, means.device)
    feat, dsum, alpha, median = _RenderSplats.apply(
        means.contiguous(), quats.contiguous(), scales.contiguous(), opacities.contiguous(), features.contiguous(),
        views)
    return finish_render(feat, dsum, alpha, median)


from engine.kernels.surfel_reference import _render_surfels  # noqa: E402  (the twin, re-exported)

__all__ = ["RenderOutput", "render_surfels", "_render_surfels", "PerspectiveCameras", "OrthoCameras"]
