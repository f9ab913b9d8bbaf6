"""Differentiable rendering of flat Gaussian surfels into perspective and orthographic views.

`render_surfels` is the public entry: it validates (engine.kernels.surfel_api), bins the
surfels into 16 x 16 tiles (engine.kernels.surfel_binning) and composites front to back per
pixel with warp kernels; a hand-written backward kernel walks each pixel's list back to
front. `_render_surfels` (engine.kernels.surfel_twin) is its pure-torch twin.

Conventions: surfel parameters and splat evaluation as in engine.kernels.surfel_math
(quaternions w, x, y, z; linear scales; opacities in [0, 1]); cameras as in
engine.kernels.surfel_cameras. Outputs are channel-last, (V, H, W[, C]), row i / column j
is the pixel centred at (j + 0.5, i + 0.5). Compositing over a zero background:
  features = sum_i w_i f_i,  w_i = alpha_i prod_{j<i} (1 - alpha_j),  alpha = sum_i w_i,
  depth = sum_i w_i z_i / alpha (0 where alpha == 0), z_i the camera-z depth of the hit,
in ascending centre depth (ties: ascending surfel index); a pixel stops before the surfel
that would bring its transmittance below 1e-4. median_depth is the z_i at which the
transmittance first drops to <= 0.5 (0 if it never does) and carries no gradient.

Kernels: one CUDA block of 256 threads per 16 x 16 tile, one CUDA warp per 8 x 4 pixels.
Each pixel walks its tile's key-ordered splat records (box, splat, features; see
engine.kernels.surfel_binning) and evaluates a splat only inside its pixel box. Backward: a
warp walks its lists back to front in step; per splat the lanes' gradients (dL/dP, dL/dopacity, dL/dfeatures) are summed across
the warp by a shuffle reduce-scatter and added once per value into per-slot accumulators,
which a per-surfel pass turns into parameter gradients (no atomics on the parameters, and
every gradient element written exactly once). On the CPU backend a warp is one thread.
"""

# no `from __future__ import annotations`: warp evaluates kernel annotations against closures

import functools
from dataclasses import dataclass
from typing import Any

import torch
import warp as wp
from torch.autograd.function import once_differentiable

from engine.kernels.launch import Launcher, StructArgs, desc, exec_of, wp_float
from engine.kernels.surfel_api import COVERED, RenderOutput, ViewBatch, check_surfels, make_views, surfel_args
from engine.kernels.surfel_binning import Binning, bin_splats, grad_width
from engine.kernels.surfel_cameras import Cameras, OrthoCameras, PerspectiveCameras
from engine.kernels.surfel_math import ALPHA_MIN, REC, T_MIN, TILE, splat_funcs


_ANY_SNIPPET = """
#if defined(__CUDA_ARCH__)
    return __any_sync(0xffffffffu, x);
#else
    return x;
#endif
"""
_MAX_SNIPPET = """
#if defined(__CUDA_ARCH__)
    return (int)__reduce_max_sync(0xffffffffu, (unsigned)x);
#else
    return x;
#endif
"""


@functools.cache
def _warp_votes():
    """Warp-wide vote and max (CUDA: the 32 lanes of a warp; CPU: one thread is its own warp)."""

    @wp.func_native(_ANY_SNIPPET)
    def warp_any(x: int) -> int: ...

    @wp.func_native(_MAX_SNIPPET)
    def warp_max(x: int) -> int: ...

    return warp_any, warp_max


def _flush_snippet(width: int, used: int, ctype: str) -> str:
    """CUDA: reduce-scatter `width` values over the warp (each step halves what a lane keeps, so
    16 values cost 16 shuffles instead of 80), then lane j adds value j once; CPU: add each value.
    Every lane of the warp must call it (full-mask shuffles)."""
    cuda = ["    const unsigned lane = threadIdx.x & 31u;"]
    chunks = [(0, 16)] if width == 16 else [(c, 32) for c in range(0, width, 32)]
    for base, n in chunks:
        steps = 4 if n == 16 else 5
        cuda.append("    {")
        cuda.append(f"        {ctype} a[{n}];")
        cuda.append(f"        #pragma unroll\n        for (int i = 0; i < {n}; ++i) a[i] = v.c[{base} + i];")
        for s in range(steps):
            h, bit = (n // 2) >> s, 16 >> s
            cuda.append(f"        {{ const bool up = (lane & {bit}u) != 0u;")
            cuda.append(f"          #pragma unroll\n          for (int i = 0; i < {h}; ++i) {{")
            cuda.append(f"            const {ctype} send = up ? a[i] : a[i + {h}];")
            cuda.append(f"            const {ctype} keep = up ? a[i + {h}] : a[i];")
            cuda.append(f"            a[i] = keep + __shfl_xor_sync(0xffffffffu, send, {bit}); }} }}")
        if n == 16:
            cuda.append("        a[0] += __shfl_xor_sync(0xffffffffu, a[0], 1);")
            cuda.append("        const int j = (lane & 1u) ? -1 : (int)(lane >> 1);")
            # lane bits 4..1 select halves 8, 4, 2, 1: value index = lane >> 1
        else:
            cuda.append("        const int j = (int)lane;")
        cuda.append(f"        if (j >= 0 && {base} + j < {used} && a[0] != {ctype}(0))")
        cuda.append(f"            wp::atomic_add(g.data + (size_t)slot * {width} + {base} + j, a[0]);")
        cuda.append("    }")
    cpu = [f"    for (int i = 0; i < {used}; ++i)",
           f"        if (v.c[i] != {ctype}(0)) wp::atomic_add(g.data + (size_t)slot * {width} + i, v.c[i]);"]
    return "\n#if defined(__CUDA_ARCH__)\n" + "\n".join(cuda) + "\n#else\n" + "\n".join(cpu) + "\n#endif\n"


@dataclass(frozen=True)
class _RasterKernels:
    PixelState: Any  # struct: depth, alpha, T, last of every pixel (the forward's record for the backward)
    fwd: Launcher
    bwd: Launcher
    proj_bwd: Launcher


@functools.cache
def _raster_kernels(C: int, F) -> _RasterKernels:
    vecC = wp.types.vector(C, F)
    GW = grad_width(C)
    vecG = wp.types.vector(GW, F)
    fn = splat_funcs(F)
    vec2, vec3, vec4, mat33 = fn.vec2, fn.vec3, fn.vec4, fn.mat33
    eval_splat, eval_splat_bwd, ray_norm_sq = fn.eval_splat, fn.eval_splat_bwd, fn.ray_norm_sq
    load_rect, load_splat, in_rect, tangents_bwd = fn.load_rect, fn.load_splat, fn.in_rect, fn.tangents_bwd
    aux_t, load4 = fn.aux_t, fn.load4
    pixel_state = wp.struct(type(f"PixelState_c{C}_{F.__name__}", (), {
        "__annotations__": {"depth": wp.array(dtype=F), "alpha": wp.array(dtype=F), "T": wp.array(dtype=F),
                            "last": wp.array(dtype=wp.int32)},
        "__module__": __name__, "__qualname__": f"PixelState_c{C}_{F.__name__}"}))
    FV = -(-C // 4)  # feature vec4 per record
    warp_any, warp_max = _warp_votes()
    module = f"surfel_raster_c{C}_{F.__name__}"
    tile_px = TILE * TILE
    ctype = "wp::float32" if F == wp.float32 else "wp::float64"

    @wp.func_native(_flush_snippet(GW, 10 + C, ctype))
    def flush_grads(g: wp.array(dtype=F), slot: int, v: vecG): ...

    @wp.func
    def pixel_of(tid: int, tiles_x: int, tiles_per_view: int) -> wp.vec4i:
        """(view, global tile, column, row) of a thread; threads of one tile are one CUDA block and each
        CUDA warp (32 consecutive threads) an 8 x 4 pixel block (compact: fewer splats per warp)."""
        local = tid % tile_px
        tile_g = tid // tile_px
        v = tile_g // tiles_per_view
        tile = tile_g - v * tiles_per_view
        ty = tile // tiles_x
        w = local // 32
        lane = local - 32 * w
        col = (tile - ty * tiles_x) * TILE + (w % 2) * 8 + lane % 8
        row = ty * TILE + (w // 2) * 4 + lane // 8
        return wp.vec4i(v, tile_g, col, row)

    @wp.func
    def load_features(rec: wp.array(dtype=vec4), b: int) -> vecC:
        """Features stored after the splat part of the record starting at vec4 index b."""
        f = vecC()
        for q in range(FV):
            v4 = load4(rec, b + REC + q)
            for c in range(4):
                if 4 * q + c < C:
                    f[4 * q + c] = v4[c]
        return f

    @wp.kernel(enable_backward=False, module=module)
    def rasterize_splats_fwd_kernel(
        lists: fn.TileLists, views: fn.Views, out_feat: wp.array(dtype=vecC), out: pixel_state,
        out_median: wp.array(dtype=F),
    ):
        ranges, rec, stride = lists.ranges, lists.rec, lists.stride
        intr, ortho, width, height = views.intr, views.ortho, views.width, views.height
        tiles_x, tiles_per_view = views.tiles_x, views.tiles_per_view
        out_depth, out_alpha, out_T, out_last = out.depth, out.alpha, out.T, out.last
        p = pixel_of(wp.tid(), tiles_x, tiles_per_view)
        if p[2] >= width or p[3] >= height:
            return
        pix = (p[0] * height + p[3]) * width + p[2]
        col = F(p[2])
        row = F(p[3])
        x = col + F(0.5)
        y = row + F(0.5)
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
        r_next = vec4()
        if start < end:
            r_next = load_rect(rec, stride * start)
        for k in range(start, end):
            r = r_next
            r_next = load_rect(rec, stride * wp.min(k + 1, end - 1))  # prefetch: its latency overlaps this splat
            if not in_rect(r, col, row):  # outside the splat's box alpha < 1/255
                continue
            P, aux = load_splat(rec, stride * k)
            alpha, g, depth, use3 = eval_splat(P, aux, K, ortho, x, y, d2)
            if alpha < F(ALPHA_MIN):
                continue
            t_next = T * (F(1.0) - alpha)
            if t_next < F(T_MIN):
                break
            w = alpha * T
            feat += w * load_features(rec, stride * k)
            dsum += w * depth
            asum += w
            if T > F(0.5) and t_next <= F(0.5):
                median = depth
            T = t_next
            last = k - start + 1
        out_feat[pix] = feat
        depth_out = F(0.0)
        if asum > F(COVERED):
            depth_out = dsum / asum
        out_depth[pix] = depth_out
        out_alpha[pix] = asum
        out_T[pix] = T
        out_last[pix] = last
        out_median[pix] = median

    # 3 blocks of 256 per multiprocessor (<= 85 registers; 2 at the ~95 it would take): latency hiding
    @wp.kernel(enable_backward=False, module=module, launch_bounds=(TILE * TILE, 3))
    def rasterize_splats_bwd_kernel(
        lists: fn.TileLists, views: fn.Views, out: pixel_state, grad_feat_out: wp.array(dtype=vecC),
        grad_depth_out: wp.array(dtype=F), grad_alpha_out: wp.array(dtype=F), grad_slot: wp.array(dtype=F),
    ):
        ranges, rec, stride, rec_slot = lists.ranges, lists.rec, lists.stride, lists.rec_slot
        intr, ortho, width, height = views.intr, views.ortho, views.width, views.height
        tiles_x, tiles_per_view = views.tiles_x, views.tiles_per_view
        out_depth, out_alpha, out_T, out_last = out.depth, out.alpha, out.T, out.last
        # no early return before the loop: every lane of a warp takes part in its votes and shuffles
        p = pixel_of(wp.tid(), tiles_x, tiles_per_view)
        valid = p[2] < width and p[3] < height
        col = F(p[2])
        row = F(p[3])
        x = col + F(0.5)
        y = row + F(0.5)
        K = intr[p[0]]
        d2 = ray_norm_sq(K, ortho, x, y)
        last = int(0)
        g_feat = vecC()
        g_dsum = F(0.0)
        tail = F(0.0)
        T = F(1.0)
        if valid:
            pix = (p[0] * height + p[3]) * width + p[2]
            last = out_last[pix]
            g_feat = grad_feat_out[pix]
            # depth = dsum / alpha where covered: its gradient splits into dsum and alpha
            g_alpha_pix = grad_alpha_out[pix]
            a_pix = out_alpha[pix]
            if a_pix > F(COVERED):
                g_dsum = grad_depth_out[pix] / a_pix
                g_alpha_pix = g_alpha_pix - g_dsum * out_depth[pix]
            T = out_T[pix]
            # alpha = 1 - t_final and d t_final / d alpha_i = -t_final / (1 - alpha_i)
            tail = -g_alpha_pix * T
        steps = warp_max(last)  # the warp walks the longest of its lanes' lists, in step
        if steps == 0:
            return
        start = ranges[p[1], 0]
        later = F(0.0)  # sum over later contributors j of w_j (g_feat . f_j + g_dsum z_j)
        r_next = load_rect(rec, stride * (start + steps - 1))
        for kk in range(steps):
            k = start + steps - 1 - kk
            box = r_next
            r_next = load_rect(rec, stride * wp.max(k - 1, start))  # prefetch
            mine = kk >= steps - last and in_rect(box, col, row)
            alpha = F(0.0)
            depth = F(0.0)
            P = mat33()
            aux = aux_t()
            if mine:
                P, aux = load_splat(rec, stride * k)
                alpha, g, depth, use3 = eval_splat(P, aux, K, ortho, x, y, d2)
            contrib = int(0)
            if alpha >= F(ALPHA_MIN):
                contrib = 1
            if warp_any(contrib) == 0:
                continue
            gv = vecG()
            if contrib != 0:
                one_minus = F(1.0) - alpha
                T = T / one_minus  # transmittance in front of this surfel
                w = alpha * T
                f = load_features(rec, stride * k)
                own = wp.dot(g_feat, f) + g_dsum * depth
                g_alpha = T * own - (later + tail) / one_minus
                later += w * own
                gP, g_o = eval_splat_bwd(P, aux[0], aux[1], K, ortho, x, y, d2, g_alpha, w * g_dsum)
                for ri in range(3):
                    for ci in range(3):
                        gv[3 * ri + ci] = gP[ri, ci]
                gv[9] = g_o
                for j in range(C):
                    gv[10 + j] = w * g_feat[j]
            flush_grads(grad_slot, rec_slot[k], gv)

    @wp.kernel(enable_backward=False, module=module)
    def project_splats_bwd_kernel(
        surf: fn.Surfels, views: fn.Views, counts: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32),
        grad_slot: wp.array(dtype=F), grads: fn.Surfels, grad_features: wp.array(dtype=vecC),
    ):
        """Per surfel: sum its per-slot gradients over the views, chain through the projection, write once."""
        quats, scales, w2c, num_views = surf.quats, surf.scales, views.w2c, views.w2c.shape[0]
        grad_means, grad_quats, grad_scales, grad_opacities = grads.means, grads.quats, grads.scales, grads.opacities
        n = wp.tid()
        N = quats.shape[0]
        g_mean = vec3()
        g_tu = vec3()  # world-frame gradient of s_u * t_u (summed over views: the chain below is linear)
        g_tv = vec3()
        g_o = F(0.0)
        g_f = vecC()
        seen = int(0)
        for v in range(num_views):
            idx = v * N + n
            count = counts[idx]
            if count == 0:
                continue
            seen = 1
            b = (offsets[idx] - count) * GW
            view = w2c[v]
            rt = mat33(view[0, 0], view[1, 0], view[2, 0], view[0, 1], view[1, 1], view[2, 1], view[0, 2], view[1, 2],
                       view[2, 2])  # R^T
            g_tu += rt @ vec3(grad_slot[b + 0], grad_slot[b + 3], grad_slot[b + 6])
            g_tv += rt @ vec3(grad_slot[b + 1], grad_slot[b + 4], grad_slot[b + 7])
            g_mean += rt @ vec3(grad_slot[b + 2], grad_slot[b + 5], grad_slot[b + 8])
            g_o += grad_slot[b + 9]
            for j in range(C):
                g_f[j] += grad_slot[b + 10 + j]
        g_q = vec4()
        g_s = vec2()
        if seen != 0:
            g_q, g_s = tangents_bwd(quats[n], scales[n], g_tu, g_tv)
        grad_means[n] = g_mean
        grad_quats[n] = g_q
        grad_scales[n] = g_s
        grad_opacities[n] = g_o
        grad_features[n] = g_f

    return _RasterKernels(pixel_state, Launcher(rasterize_splats_fwd_kernel, TILE * TILE),
                          Launcher(rasterize_splats_bwd_kernel, TILE * TILE), Launcher(project_splats_bwd_kernel))


def _pixel_state(k: _RasterKernels, depth, alpha, T, last) -> StructArgs:
    return StructArgs(k.PixelState, depth=desc(depth), alpha=desc(alpha), T=desc(T), last=desc(last))


def rasterize_splats_fwd(features, views: ViewBatch, binning: Binning, ex=None):
    """(features (V,H,W,C), depth (V,H,W), alpha, final T, last walked list position (int32), median depth)."""
    C = features.shape[1]
    k = _raster_kernels(C, wp_float(features.dtype))
    V, H, W = views.num_views, views.height, views.width
    opts = dict(dtype=features.dtype, device=features.device)
    feat = torch.empty((V, H, W, C), **opts)
    depth, alpha, T, median = (torch.empty((V, H, W), **opts) for _ in range(4))
    last = torch.empty((V, H, W), dtype=torch.int32, device=features.device)
    device, stream = ex if ex is not None else exec_of(features)
    k.fwd(V * views.tiles_per_view * TILE * TILE, [
        binning.args(), views.args(), desc(feat, C), _pixel_state(k, depth, alpha, T, last), desc(median)], device,
        stream)
    return feat, depth, alpha, T, last, median


def rasterize_splats_bwd(features, views: ViewBatch, binning: Binning, depth, alpha, T, last, g_feat, g_depth,
                         g_alpha, ex=None) -> torch.Tensor:
    """Accumulate the per-slot gradient records (capacity, grad_width(C)): dL/dP, dL/dopacity, dL/dfeatures."""
    C = features.shape[1]
    k = _raster_kernels(C, wp_float(features.dtype))
    if binning.grad_slot is None:  # binned without gradients requested
        binning.grad_slot = features.new_zeros((max(binning.capacity, 1), grad_width(C)))
    elif binning.grad_used:  # a second backward through the same graph (retain_graph): start again at zero
        binning.grad_slot.zero_()
    binning.grad_used = True
    if binning.num_keys == 0:
        return binning.grad_slot
    device, stream = ex if ex is not None else exec_of(features)
    k.bwd(views.num_views * views.tiles_per_view * TILE * TILE, [
        binning.args(), views.args(), _pixel_state(k, depth, alpha, T, last), desc(g_feat, C), desc(g_depth),
        desc(g_alpha), desc(binning.grad_slot)], device, stream)
    return binning.grad_slot


def project_splats_bwd(grad_slot, means, quats, scales, opacities, features, views: ViewBatch, binning: Binning,
                       ex=None):
    """(dL/dmeans, dL/dquats, dL/dscales, dL/dopacities, dL/dfeatures) from the per-slot records."""
    N, C = quats.shape[0], features.shape[1]
    k = _raster_kernels(C, wp_float(quats.dtype))
    grads = (quats.new_empty((N, 3)), torch.empty_like(quats), torch.empty_like(scales), quats.new_empty(N),
             torch.empty_like(features))
    device, stream = ex if ex is not None else exec_of(quats)
    k.proj_bwd(N, [
        surfel_args(means, quats, scales, opacities), views.args(), desc(binning.counts), desc(binning.offsets),
        desc(grad_slot), surfel_args(*grads[:4]), desc(grads[4], C)], device, stream)
    return grads


def render_splats_fwd(means, quats, scales, opacities, features, views: ViewBatch, need_grad: bool = False):
    """Bin and rasterise; the key count is checked after the rasteriser is queued (re-binned on overflow)."""
    ex = exec_of(means)
    binning = bin_splats(means, quats, scales, opacities, features, views, need_grad=need_grad, ex=ex)
    out = rasterize_splats_fwd(features, views, binning, ex)
    if not binning.resolve():
        binning = bin_splats(means, quats, scales, opacities, features, views, exact=True, need_grad=need_grad, ex=ex)
        out = rasterize_splats_fwd(features, views, binning, ex)
    return binning, out


class _RenderSplats(torch.autograd.Function):
    """(means, quats, scales, opacities, features) -> (features, depth, alpha, median depth).

    alpha = sum of weights = 1 - final transmittance; depth = sum w_i z_i / alpha where covered.
    """

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, features, views: ViewBatch, need_grad: bool):
        # unused outputs (median depth always) get None, not a zero tensor made on every backward
        ctx.set_materialize_grads(False)
        ctx.empty = means.shape[0] == 0
        if ctx.empty:  # nothing to bin (and warp cannot view empty tensors of odd strides)
            shape = (views.num_views, views.height, views.width)
            ctx.mark_non_differentiable(median := means.new_zeros(shape))
            ctx.shapes = [t.shape for t in (means, quats, scales, opacities, features)]
            return means.new_zeros(shape + (features.shape[1],)), means.new_zeros(shape), means.new_zeros(shape), median
        binning, (feat, depth, alpha, T, last, median) = render_splats_fwd(means, quats, scales, opacities, features,
                                                                           views, need_grad)
        ctx.views, ctx.binning, ctx.last, ctx.T = views, binning, last, T
        ctx.save_for_backward(means, quats, scales, opacities, features, depth, alpha)
        ctx.mark_non_differentiable(median)
        return feat, depth, alpha, median

    @staticmethod
    @once_differentiable
    def backward(ctx, g_feat, g_depth, g_alpha, _g_median):
        if ctx.empty:
            like = next(g for g in (g_feat, g_depth, g_alpha) if g is not None)
            return (*(like.new_zeros(shape) for shape in ctx.shapes), None, None)
        means, quats, scales, opacities, features, depth, alpha = ctx.saved_tensors
        views, binning = ctx.views, ctx.binning
        if g_feat is None:
            g_feat = features.new_zeros(depth.shape + (features.shape[1],))
        g_depth = torch.zeros_like(depth) if g_depth is None else g_depth
        g_alpha = torch.zeros_like(alpha) if g_alpha is None else g_alpha
        ex = exec_of(features)
        grad_slot = rasterize_splats_bwd(features, views, binning, depth, alpha, ctx.T, ctx.last, g_feat.contiguous(),
                                         g_depth.contiguous(), g_alpha.contiguous(), ex)
        return (*project_splats_bwd(grad_slot, means, quats, scales, opacities, features, views, binning, ex), None,
                None)


def render_surfels(means, quats, scales, opacities, features, cameras: Cameras) -> RenderOutput:
    """Render N surfels into every view of `cameras` (see the module docstring for the function).

    means (N, 3), quats (N, 4) wxyz, scales (N, 2) linear, opacities (N,), features (N, C):
    one float dtype and device; gradients flow to all five. Runs on the tensors' device and
    torch's current stream. The only host sync reads the number of tile keys, after the
    forward kernels are queued (right after the scan for a camera configuration seen first).
    """
    check_surfels(means, quats, scales, opacities, features)
    views = make_views(cameras, means.dtype, means.device)
    params = (means.contiguous(), quats.contiguous(), scales.contiguous(), opacities.contiguous(),
              features.contiguous())
    need_grad = torch.is_grad_enabled() and any(t.requires_grad for t in params)
    feat, depth, alpha, median = _RenderSplats.apply(*params, views, need_grad)
    return RenderOutput(feat, depth, alpha, median)


__all__ = ["Cameras", "OrthoCameras", "PerspectiveCameras", "RenderOutput", "render_surfels"]
