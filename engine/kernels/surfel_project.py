"""Projection and tile binning of flat Gaussian surfels (2DGS splats), warp kernels + torch twin.

Surfel parameters (N surfels):
- means (N, 3): centre, world frame, metres.
- quats (N, 4): rotation as a quaternion in (w, x, y, z) order; normalised here
  (q / max(|q|, 1e-12), gradients flow through the normalisation). The rotation's first two
  columns are the surfel's tangent axes u, v; the third (the normal) is unused.
- scales (N, 2): standard deviations along u and v in metres (linear, not log: pass
  exp(log_scales)). The third scale is zero (flat).
- opacities (N,): in [0, 1] (post-sigmoid).

Splat in camera space: P = [s_u R t_u | s_v R t_v | R mu + t] (3 x 3, columns tangent u,
tangent v, centre; rows camera x, y, z) for a view with world_to_cam = [R | t]. A pixel
(x, y) (pixel centres at integer + 0.5) sees the surfel at local (u, v) where its ray meets
the surfel plane (2DGS ray-splat intersection), rho3 = u^2 + v^2; the screen-space low-pass
fallback is rho2 = 2 |(x, y) - projected centre|^2 (a 1/sqrt(2) px Gaussian); rho3 is
ignored where the ray meets the plane at |cos(ray, normal)| < 1e-3 (edge-on: there the
intersection is 0/0 for rays inside the plane), and
alpha = min(0.99, opacity * exp(-min(rho3, rho2) / 2)), dropped below 1/255. Depth is the
camera z of the ray-plane intersection when rho3 is used, of the centre otherwise.

Culling (a view does not see a surfel): centre depth outside (near, far), opacity <= 1/255,
or the cut-off disc u^2 + v^2 <= 2 ln(255 opacity) (outside it alpha < 1/255) not entirely
beyond the near plane. The pixel box of the projected disc (exact, from the dual conic)
united with the low-pass disc and padded by 1 px covers every pixel with alpha >= 1/255,
so binning never changes the image.

Binning: count the 16 x 16 tiles each (view, surfel) touches, inclusive scan, emit one key
per touched tile, key = (view * tiles_per_view + tile) << 32 | float32 bits of centre depth
(depth > 0, so the bits sort like the value), stable radix sort, per-tile [start, end).
The splat of (v, n) is stored once, at slot = first key index of (v, n).
"""

# no `from __future__ import annotations`: warp evaluates kernel annotations against closures

import functools
from dataclasses import dataclass

import torch
import warp as wp

from engine.kernels.device import on_torch_stream, warp_device

TILE = 16  # pixels per tile side; one CUDA block of 256 threads rasterises one tile
ALPHA_MIN = 1.0 / 255.0  # contributions below are skipped (and bound the footprint)
ALPHA_MAX = 0.99  # keeps 1 - alpha away from 0 so the backward can divide by it
T_MIN = 1e-4  # a pixel stops once its transmittance would fall below this
LOWPASS = 2.0  # rho2 = LOWPASS * |d|^2: screen-space fallback of variance 1 / LOWPASS px^2
RHO3_MAX = 1e10  # ray nearly parallel to the surfel plane: ray-splat intersection unusable
GRAZE_COS = 1e-3  # |cos(ray, surfel normal)| below this: the intersection is ill-conditioned
QUAT_EPS = 1e-12  # as torch.nn.functional.normalize
CUT_MARGIN = 1e-3  # rho beyond 2 ln(255 o) + margin is rejected before exp: surely alpha < 1/255
AUX = 5  # per-slot record: opacity, grazing threshold, projected centre x, y, rho cut-off


def wp_float(dtype: torch.dtype):
    if dtype == torch.float32:
        return wp.float32
    if dtype == torch.float64:
        return wp.float64
    raise TypeError(f"surfel kernels need float32 or float64, got {dtype}")


@functools.cache
def splat_funcs(F):
    """Warp functions shared by projection and rasterisation, for scalar type F."""
    vec2 = wp.types.vector(2, F)
    vec3 = wp.types.vector(3, F)
    vec4 = wp.types.vector(4, F)
    mat33 = wp.types.matrix((3, 3), F)
    mat44 = wp.types.matrix((4, 4), F)
    aux_t = wp.types.vector(AUX, F)
    neg_two_lowpass = -2.0 * LOWPASS  # folded here: warp types arithmetic on Python floats as float32

    @wp.func
    def quat_tangents(q: vec4) -> tuple[vec3, vec3]:
        w, x, y, z = q[0], q[1], q[2], q[3]
        one, two = F(1.0), F(2.0)
        r1 = vec3(one - two * (y * y + z * z), two * (x * y + w * z), two * (x * z - w * y))
        r2 = vec3(two * (x * y - w * z), one - two * (x * x + z * z), two * (y * z + w * x))
        return r1, r2

    @wp.func
    def splat_camera(mean: vec3, quat: vec4, scale: vec2, w2c: mat44) -> mat33:
        qn = quat / wp.max(wp.length(quat), F(QUAT_EPS))
        r1, r2 = quat_tangents(qn)
        rot = mat33(w2c[0, 0], w2c[0, 1], w2c[0, 2], w2c[1, 0], w2c[1, 1], w2c[1, 2], w2c[2, 0], w2c[2, 1], w2c[2, 2])
        t = vec3(w2c[0, 3], w2c[1, 3], w2c[2, 3])
        return wp.matrix_from_cols(rot @ (r1 * scale[0]), rot @ (r2 * scale[1]), rot @ mean + t)

    @wp.func
    def homog_row(P: mat33, ortho: int) -> vec3:
        # third row of the pixel-homogeneous map (u, v, 1) -> (x w, y w, w)
        if ortho != 0:
            return vec3(F(0.0), F(0.0), F(1.0))
        return P[2]

    @wp.func
    def splat_pixel_rect(P: mat33, opacity: F, intr: vec4, ortho: int, near: F, far: F, width: int,
                         height: int) -> wp.vec4i:
        """(col0, row0, col1, row1) inclusive pixel range that can see alpha >= 1/255; col1 < col0 if culled."""
        empty = wp.vec4i(0, 0, -1, -1)
        mz = P[2, 2]
        if not (mz > near and mz < far and opacity * F(255.0) > F(1.0)):
            return empty
        r2 = F(2.0) * wp.log(F(255.0) * opacity)
        if mz - wp.sqrt(r2 * (P[2, 0] * P[2, 0] + P[2, 1] * P[2, 1])) <= near:
            return empty
        wr = homog_row(P, ortho)
        m0 = intr[0] * P[0] + intr[2] * wr
        m1 = intr[1] * P[1] + intr[3] * wr
        ir2 = F(1.0) / r2
        # dual conic of the disc u^2 + v^2 = r2: C* = M diag(1, 1, -1/r2) M^T; c22 < 0 as the disc is in front
        c22 = wr[0] * wr[0] + wr[1] * wr[1] - wr[2] * wr[2] * ir2
        c00 = m0[0] * m0[0] + m0[1] * m0[1] - m0[2] * m0[2] * ir2
        c11 = m1[0] * m1[0] + m1[1] * m1[1] - m1[2] * m1[2] * ir2
        c02 = m0[0] * wr[0] + m0[1] * wr[1] - m0[2] * wr[2] * ir2
        c12 = m1[0] * wr[0] + m1[1] * wr[1] - m1[2] * wr[2] * ir2
        xc = c02 / c22
        yc = c12 / c22
        hx = wp.sqrt(wp.max(xc * xc - c00 / c22, F(0.0)))
        hy = wp.sqrt(wp.max(yc * yc - c11 / c22, F(0.0)))
        pcx = m0[2] / wr[2]
        pcy = m1[2] / wr[2]
        rl = wp.sqrt(r2 / F(LOWPASS))
        x0 = wp.min(xc - hx, pcx - rl) - F(1.0)
        x1 = wp.max(xc + hx, pcx + rl) + F(1.0)
        y0 = wp.min(yc - hy, pcy - rl) - F(1.0)
        y1 = wp.max(yc + hy, pcy + rl) + F(1.0)
        if not (wp.isfinite(x0) and wp.isfinite(x1) and wp.isfinite(y0) and wp.isfinite(y1)):
            return empty
        # pixel j is covered when its centre j + 0.5 lies in [x0, x1]; clamp before the int cast
        wf = F(width)
        hf = F(height)
        j0 = int(wp.ceil(wp.clamp(x0 - F(0.5), F(-1.0), wf)))
        j1 = int(wp.floor(wp.clamp(x1 - F(0.5), F(-1.0), wf)))
        i0 = int(wp.ceil(wp.clamp(y0 - F(0.5), F(-1.0), hf)))
        i1 = int(wp.floor(wp.clamp(y1 - F(0.5), F(-1.0), hf)))
        j0 = wp.max(j0, 0)
        i0 = wp.max(i0, 0)
        j1 = wp.min(j1, width - 1)
        i1 = wp.min(i1, height - 1)
        if j0 > j1 or i0 > i1:
            return empty
        return wp.vec4i(j0, i0, j1, i1)

    @wp.func
    def graze_threshold(P: mat33, intr: vec4) -> F:
        """cw^2 must exceed this times |d|^2: cw = fx fy (t_u x t_v) . d for the pixel ray d = (x', y', 1)."""
        tu = vec3(P[0, 0], P[1, 0], P[2, 0])
        tv = vec3(P[0, 1], P[1, 1], P[2, 1])
        s = F(GRAZE_COS) * intr[0] * intr[1]
        return s * s * wp.length_sq(wp.cross(tu, tv))

    @wp.func
    def ray_norm_sq(intr: vec4, ortho: int, x: F, y: F) -> F:
        if ortho != 0:
            return F(1.0)
        dx = (x - intr[2]) / intr[0]
        dy = (y - intr[3]) / intr[1]
        return dx * dx + dy * dy + F(1.0)

    @wp.func
    def splat_aux(P: mat33, opacity: F, intr: vec4, ortho: int) -> aux_t:
        """Per-slot constants of eval_splat (computed once per splat, not per pixel)."""
        wr = homog_row(P, ortho)
        cut = F(RHO3_MAX)
        if opacity * F(255.0) > F(1.0):
            cut = F(2.0) * wp.log(F(255.0) * opacity) + F(CUT_MARGIN)
        return aux_t(opacity, graze_threshold(P, intr), intr[0] * P[0, 2] / wr[2] + intr[2],
                     intr[1] * P[1, 2] / wr[2] + intr[3], cut)

    @wp.func
    def eval_splat(P: mat33, aux: aux_t, intr: vec4, ortho: int, x: F, y: F, d2: F) -> tuple[F, F, F, int]:
        """(alpha before the 1/255 cut (0 if surely below), G, depth, 1 if the ray-splat intersection is used).

        aux = splat_aux(P, opacity, intr, ortho), d2 = ray_norm_sq(intr, ortho, x, y) (hoisted by the callers).
        """
        wr = homog_row(P, ortho)
        a = intr[0] * P[0] + (intr[2] - x) * wr
        b = intr[1] * P[1] + (intr[3] - y) * wr
        c = wp.cross(a, b)
        q3 = c[0] * c[0] + c[1] * c[1]
        w2 = c[2] * c[2]
        rho3 = F(RHO3_MAX)
        if w2 > aux[1] * d2 and w2 * F(RHO3_MAX) > q3:
            rho3 = q3 / w2
        dx = x - aux[2]
        dy = y - aux[3]
        rho2 = F(LOWPASS) * (dx * dx + dy * dy)
        use3 = 0
        rho = rho2
        if rho3 < F(RHO3_MAX) and rho3 <= rho2:
            use3 = 1
            rho = rho3
        if rho > aux[4]:  # most pairs of a tile list: skip exp and the depth division
            return F(0.0), F(0.0), F(0.0), use3
        depth = P[2, 2]
        if use3 != 0:
            depth = wp.dot(P[2], c) / c[2]
        g = wp.exp(F(-0.5) * rho)
        return wp.min(F(ALPHA_MAX), aux[0] * g), g, depth, use3

    @wp.func
    def eval_splat_bwd(P: mat33, opacity: F, graze: F, intr: vec4, ortho: int, x: F, y: F, d2: F, g_alpha: F,
                       g_depth: F) -> tuple[mat33, F]:
        """Gradient of (alpha, depth) -> (P, opacity), given dL/dalpha and dL/ddepth (graze: no gradient)."""
        wr = homog_row(P, ortho)
        a = intr[0] * P[0] + (intr[2] - x) * wr
        b = intr[1] * P[1] + (intr[3] - y) * wr
        c = wp.cross(a, b)
        q3 = c[0] * c[0] + c[1] * c[1]
        w2 = c[2] * c[2]
        rho3 = F(RHO3_MAX)
        if w2 > graze * d2 and w2 * F(RHO3_MAX) > q3:
            rho3 = q3 / w2
        mx = intr[0] * P[0, 2] / wr[2]
        my = intr[1] * P[1, 2] / wr[2]
        dx = x - (mx + intr[2])
        dy = y - (my + intr[3])
        rho2 = F(LOWPASS) * (dx * dx + dy * dy)
        use3 = rho3 < F(RHO3_MAX) and rho3 <= rho2
        rho = rho2
        if use3:
            rho = rho3
        g = wp.exp(F(-0.5) * rho)
        g_o = F(0.0)
        g_rho = F(0.0)
        if opacity * g < F(ALPHA_MAX):
            g_o = g_alpha * g
            g_rho = F(-0.5) * g * opacity * g_alpha
        gP = mat33()
        if use3:
            zc = F(1.0) / c[2]
            depth = wp.dot(P[2], c) * zc
            g_c = vec3(F(2.0) * c[0] / w2, F(2.0) * c[1] / w2, F(-2.0) * q3 / (w2 * c[2])) * g_rho
            g_c = g_c + (g_depth * zc) * P[2]
            g_c = g_c - vec3(F(0.0), F(0.0), g_depth * depth * zc)
            g_a = wp.cross(b, g_c)
            g_b = wp.cross(g_c, a)
            g_w = (intr[2] - x) * g_a + (intr[3] - y) * g_b
            g_z = (g_depth * zc) * c
            if ortho == 0:
                g_z = g_z + g_w
            gP = wp.matrix_from_rows(intr[0] * g_a, intr[1] * g_b, g_z)
        else:
            # rho2 = LOWPASS (dx^2 + dy^2), d = pixel - projected centre
            g_cx = F(neg_two_lowpass) * dx * g_rho
            g_cy = F(neg_two_lowpass) * dy * g_rho
            gP[0, 2] = g_cx * intr[0] / wr[2]
            gP[1, 2] = g_cy * intr[1] / wr[2]
            gP[2, 2] = g_depth
            if ortho == 0:
                gP[2, 2] = g_depth - (g_cx * mx + g_cy * my) / wr[2]
        return gP, g_o

    return {
        "quat_tangents": quat_tangents,
        "splat_camera": splat_camera,
        "splat_pixel_rect": splat_pixel_rect,
        "eval_splat": eval_splat,
        "splat_aux": splat_aux,
        "aux_t": aux_t,
        "ray_norm_sq": ray_norm_sq,
        "eval_splat_bwd": eval_splat_bwd,
    }


@functools.cache
def _project_kernels(F):
    vec2 = wp.types.vector(2, F)
    vec3 = wp.types.vector(3, F)
    vec4 = wp.types.vector(4, F)
    mat33 = wp.types.matrix((3, 3), F)
    mat44 = wp.types.matrix((4, 4), F)
    fn = splat_funcs(F)
    splat_camera, splat_pixel_rect, quat_tangents = fn["splat_camera"], fn["splat_pixel_rect"], fn["quat_tangents"]
    splat_aux, aux_t = fn["splat_aux"], fn["aux_t"]
    module = f"surfel_project_{F.__name__}"

    @wp.kernel(enable_backward=False, module=module)
    def count_splat_tiles_kernel(
        means: wp.array(dtype=vec3), quats: wp.array(dtype=vec4), scales: wp.array(dtype=vec2),
        opacities: wp.array(dtype=F), w2c: wp.array(dtype=mat44), intr: wp.array(dtype=vec4), ortho: int,
        near: F, far: F, width: int, height: int, counts: wp.array(dtype=wp.int32),
    ):
        v, n = wp.tid()
        out = v * means.shape[0] + n
        view = w2c[v]
        mu = means[n]
        # cheap depth cull first: most surfels of a large field are behind or far away
        mz = view[2, 0] * mu[0] + view[2, 1] * mu[1] + view[2, 2] * mu[2] + view[2, 3]
        if not (mz > near and mz < far):
            counts[out] = 0
            return
        P = splat_camera(mu, quats[n], scales[n], view)
        r = splat_pixel_rect(P, opacities[n], intr[v], ortho, near, far, width, height)
        if r[2] < r[0]:
            counts[out] = 0
            return
        counts[out] = (r[2] // TILE - r[0] // TILE + 1) * (r[3] // TILE - r[1] // TILE + 1)

    @wp.kernel(enable_backward=False, module=module)
    def emit_splat_keys_kernel(
        means: wp.array(dtype=vec3), quats: wp.array(dtype=vec4), scales: wp.array(dtype=vec2),
        opacities: wp.array(dtype=F), w2c: wp.array(dtype=mat44), intr: wp.array(dtype=vec4), ortho: int,
        near: F, far: F, width: int, height: int, tiles_x: int, tiles_per_view: int,
        counts: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32),
        keys: wp.array(dtype=wp.int64), values: wp.array(dtype=wp.int32),
        splat_P: wp.array(dtype=mat33), splat_aux_out: wp.array(dtype=aux_t), splat_id: wp.array(dtype=wp.int32),
    ):
        v, n = wp.tid()
        idx = v * means.shape[0] + n
        count = counts[idx]
        if count == 0:
            return
        slot = offsets[idx] - count  # offsets is the inclusive scan
        P = splat_camera(means[n], quats[n], scales[n], w2c[v])
        o = opacities[n]
        r = splat_pixel_rect(P, o, intr[v], ortho, near, far, width, height)
        splat_P[slot] = P
        splat_aux_out[slot] = splat_aux(P, o, intr[v], ortho)
        splat_id[slot] = n
        depth_bits = wp.int64(wp.cast(wp.float32(P[2, 2]), wp.int32))
        k = slot
        for ty in range(r[1] // TILE, r[3] // TILE + 1):
            for tx in range(r[0] // TILE, r[2] // TILE + 1):
                tile = v * tiles_per_view + ty * tiles_x + tx
                keys[k] = (wp.int64(tile) << wp.int64(32)) | depth_bits
                values[k] = slot
                k += 1

    @wp.kernel(enable_backward=False, module=module)
    def find_tile_ranges_kernel(keys: wp.array(dtype=wp.int64), count: int, ranges: wp.array2d(dtype=wp.int32)):
        i = wp.tid()
        tile = int(keys[i] >> wp.int64(32))
        if i == 0:
            ranges[tile, 0] = 0
        elif int(keys[i - 1] >> wp.int64(32)) != tile:
            ranges[tile, 0] = i
        if i == count - 1:
            ranges[tile, 1] = count
        elif int(keys[i + 1] >> wp.int64(32)) != tile:
            ranges[tile, 1] = i + 1

    @wp.kernel(enable_backward=False, module=module)
    def project_splats_bwd_kernel(
        quats: wp.array(dtype=vec4), scales: wp.array(dtype=vec2), w2c: wp.array(dtype=mat44),
        counts: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32), grad_P: wp.array(dtype=mat33),
        grad_means: wp.array(dtype=vec3), grad_quats: wp.array(dtype=vec4), grad_scales: wp.array(dtype=vec2),
    ):
        v, n = wp.tid()
        idx = v * quats.shape[0] + n
        count = counts[idx]
        if count == 0:
            return
        gP = grad_P[offsets[idx] - count]
        view = w2c[v]
        rot = mat33(view[0, 0], view[0, 1], view[0, 2], view[1, 0], view[1, 1], view[1, 2], view[2, 0], view[2, 1],
                    view[2, 2])
        rt = wp.transpose(rot)
        g_tu = rt @ vec3(gP[0, 0], gP[1, 0], gP[2, 0])  # world-frame gradient of s_u * t_u
        g_tv = rt @ vec3(gP[0, 1], gP[1, 1], gP[2, 1])
        wp.atomic_add(grad_means, n, rt @ vec3(gP[0, 2], gP[1, 2], gP[2, 2]))
        q = quats[n]
        qlen = wp.length(q)
        inv = F(1.0) / wp.max(qlen, F(QUAT_EPS))
        qn = q * inv
        r1, r2 = quat_tangents(qn)
        s = scales[n]
        wp.atomic_add(grad_scales, n, vec2(wp.dot(r1, g_tu), wp.dot(r2, g_tv)))
        g1 = g_tu * s[0]
        g2 = g_tv * s[1]
        w, x, y, z = qn[0], qn[1], qn[2], qn[3]
        two = F(2.0)
        four = F(4.0)
        # d r1 / d(w, x, y, z) and d r2 / d(w, x, y, z), dotted with the column gradients
        gw = wp.dot(g1, vec3(F(0.0), two * z, -two * y)) + wp.dot(g2, vec3(-two * z, F(0.0), two * x))
        gx = wp.dot(g1, vec3(F(0.0), two * y, two * z)) + wp.dot(g2, vec3(two * y, -four * x, two * w))
        gy = wp.dot(g1, vec3(-four * y, two * x, -two * w)) + wp.dot(g2, vec3(two * x, F(0.0), two * z))
        gz = wp.dot(g1, vec3(-four * z, two * w, two * x)) + wp.dot(g2, vec3(-two * w, -four * z, two * y))
        gq = vec4(gw, gx, gy, gz)
        if qlen > F(QUAT_EPS):
            gq = (gq - qn * wp.dot(qn, gq)) * inv
        else:
            gq = gq * inv
        wp.atomic_add(grad_quats, n, gq)

    return {
        "count": count_splat_tiles_kernel,
        "emit": emit_splat_keys_kernel,
        "ranges": find_tile_ranges_kernel,
        "bwd": project_splats_bwd_kernel,
        "types": (vec2, vec3, vec4, mat33, mat44, aux_t),
    }


@dataclass(frozen=True)
class ViewBatch:
    """Everything the kernels need about the views of one render call (tensors in the surfels' dtype)."""

    w2c: torch.Tensor  # (V, 4, 4) world -> camera
    intr: torch.Tensor  # (V, 4) fx, fy, cx, cy in pixels (ortho: 1/mpp, 1/mpp, W/2, H/2)
    ortho: bool
    width: int
    height: int
    near: float
    far: float

    @property
    def num_views(self) -> int:
        return int(self.w2c.shape[0])

    @property
    def tiles_x(self) -> int:
        return (self.width + TILE - 1) // TILE

    @property
    def tiles_y(self) -> int:
        return (self.height + TILE - 1) // TILE

    @property
    def tiles_per_view(self) -> int:
        return self.tiles_x * self.tiles_y


@dataclass(frozen=True)
class Binning:
    """Sorted per-tile splat lists of one render call (all on the surfels' device)."""

    counts: torch.Tensor  # (V * N,) int32 tiles touched by (v, n), 0 if culled
    offsets: torch.Tensor  # (V * N,) int32 inclusive scan of counts; splat slot = offsets - counts
    values: torch.Tensor  # (K,) int32 splat slot per sorted key
    ranges: torch.Tensor  # (V * tiles_per_view, 2) int32 [start, end) into values
    splat_P: torch.Tensor  # (K, 3, 3) camera-space splat per slot (unused slots are garbage)
    splat_aux: torch.Tensor  # (K, AUX) per slot: opacity, grazing threshold, centre pixel x, y, rho cut-off
    splat_id: torch.Tensor  # (K,) int32 surfel index per slot

    @property
    def num_keys(self) -> int:
        return int(self.values.shape[0])


def wp_view(t: torch.Tensor, dtype=None):
    """Bare warp descriptor of a contiguous tensor (no copy, no .grad allocation).

    It skips warp's launch-time shape checks: callers pass exactly the kernel's ndim.
    """
    return wp.from_torch(t, dtype=dtype, requires_grad=False, return_ctype=True)


def bin_splats(means, quats, scales, opacities, views: ViewBatch) -> Binning:
    """Project, cull and bin surfels into 16 x 16 tiles of every view; one host sync (the key count)."""
    device = warp_device(means)
    F = wp_float(means.dtype)
    k = _project_kernels(F)
    vec2, vec3, vec4, mat33, mat44, aux_t = k["types"]
    V, N = views.num_views, means.shape[0]
    tdev, tdt = means.device, means.dtype
    counts = torch.empty(V * N, dtype=torch.int32, device=tdev)
    offsets = torch.empty_like(counts)
    geom = [wp_view(means, vec3), wp_view(quats, vec4), wp_view(scales, vec2), wp_view(opacities),
            wp_view(views.w2c, mat44), wp_view(views.intr, vec4), int(views.ortho), views.near, views.far, views.width, views.height]
    with on_torch_stream(device):
        wp.launch(k["count"], dim=(V, N), inputs=[*geom, wp_view(counts)], device=device)
        wp.utils.array_scan(wp.from_torch(counts), wp.from_torch(offsets), inclusive=True)
    num_keys = int(offsets[-1].item()) if V * N > 0 else 0  # the one host sync: sizes the key buffers
    keys = torch.empty(2 * max(num_keys, 1), dtype=torch.int64, device=tdev)
    values = torch.empty(2 * max(num_keys, 1), dtype=torch.int32, device=tdev)
    splat_P = torch.empty((num_keys, 3, 3), dtype=tdt, device=tdev)
    splat_aux = torch.empty((num_keys, AUX), dtype=tdt, device=tdev)
    splat_id = torch.empty(num_keys, dtype=torch.int32, device=tdev)
    ranges = torch.zeros((V * views.tiles_per_view, 2), dtype=torch.int32, device=tdev)
    if num_keys > 0:
        with on_torch_stream(device):
            wp.launch(k["emit"], dim=(V, N), inputs=[
                *geom, views.tiles_x, views.tiles_per_view, wp_view(counts), wp_view(offsets), wp_view(keys),
                wp_view(values),
                wp_view(splat_P, mat33), wp_view(splat_aux, aux_t), wp_view(splat_id)], device=device)
            end_bit = 32 + max(1, (V * views.tiles_per_view).bit_length())
            wp.utils.radix_sort_pairs(wp.from_torch(keys), wp.from_torch(values), num_keys, 0, end_bit)
            wp.launch(k["ranges"], dim=num_keys, inputs=[wp_view(keys), num_keys, wp_view(ranges)], device=device)
    return Binning(counts, offsets, values[:num_keys], ranges, splat_P, splat_aux, splat_id)


def project_splats_bwd(grad_P, quats, scales, views: ViewBatch, binning: Binning, grad_means, grad_quats, grad_scales):
    """Accumulate dL/d(means, quats, scales) from dL/dP per splat slot (atomics: several views per surfel)."""
    device = warp_device(quats)
    k = _project_kernels(wp_float(quats.dtype))
    vec2, vec3, vec4, mat33, mat44, aux_t = k["types"]
    V, N = views.num_views, quats.shape[0]
    if binning.num_keys == 0 or N == 0:
        return
    with on_torch_stream(device):
        wp.launch(k["bwd"], dim=(V, N), inputs=[
            wp_view(quats, vec4), wp_view(scales, vec2), wp_view(views.w2c, mat44), wp_view(binning.counts),
            wp_view(binning.offsets), wp_view(grad_P, mat33), wp_view(grad_means, vec3), wp_view(grad_quats, vec4),
            wp_view(grad_scales, vec2)], device=device)


# ---------------------------------------------------------------------------------------------
# pure-torch twin of the projection (used by the reference renderer and the benchmark)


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

