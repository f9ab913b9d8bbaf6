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
so binning never changes the image, and the rasteriser skips a splat at pixels outside its
box before evaluating it.

Binning: count the 16 x 16 tiles each (view, surfel) touches, inclusive scan, emit one key
per touched tile, key = (view * tiles_per_view + tile) << D | (float32 bits of centre depth -
float32 bits of near) (near < depth < far, so the offset sorts like the depth and fits D =
bit_length(bits(far) - bits(near)) bits), stable radix sort of the tile + D low bits, then one
pass over the sorted keys writes per-tile [start, end) and gathers every key's splat record
(pixel rect, P, per-splat constants) into key order, so the rasteriser reads contiguous records
without an indirection. The splat of (v, n) is computed once, at slot = first key index of
(v, n); gradients are accumulated per slot. Equal keys keep slot order, i.e. ascending surfel
index. The key buffers are sized by a capacity remembered per camera configuration (CUDA: no
host sync before the sort; unused entries hold a sentinel key that sorts last); the true key
count is read back once the caller has queued the rasteriser, and an overflow re-bins with
the exact count (`Binning.resolve`).
"""

# no `from __future__ import annotations`: warp evaluates kernel annotations against closures

import functools
import struct
from dataclasses import dataclass, field

import torch
import warp as wp

from engine.kernels.launch import Launcher, desc, desc2d, exec_of

TILE = 16  # pixels per tile side; one CUDA block of 256 threads rasterises one tile
ALPHA_MIN = 1.0 / 255.0  # contributions below are skipped (and bound the footprint)
ALPHA_MAX = 0.99  # keeps 1 - alpha away from 0 so the backward can divide by it
T_MIN = 1e-4  # a pixel stops once its transmittance would fall below this
LOWPASS = 2.0  # rho2 = LOWPASS * |d|^2: screen-space fallback of variance 1 / LOWPASS px^2
RHO3_MAX = 1e10  # ray nearly parallel to the surfel plane: ray-splat intersection unusable
GRAZE_COS = 1e-3  # |cos(ray, surfel normal)| below this: the intersection is ill-conditioned
QUAT_EPS = 1e-12  # as torch.nn.functional.normalize
CUT_MARGIN = 1e-3  # rho beyond 2 ln(255 o) + margin is rejected before exp: surely alpha < 1/255
AUX = 5  # per-splat constants: opacity, grazing threshold, projected centre x, y, rho cut-off
REC = 5  # splat record = 5 x vec4: rect (col0, row0, col1, row1), P (9), opacity, graze, cut, cx, cy, 0, 0
# (key-ordered records append the surfel's features, padded to whole vec4: rec_stride = REC + ceil(C / 4))
CAPACITY_SLACK = 1.25  # key buffers are sized 25 % above the last count of the same camera setup
CAPACITY_ROUND = 4096


def wp_float(dtype: torch.dtype):
    if dtype == torch.float32:
        return wp.float32
    if dtype == torch.float64:
        return wp.float64
    raise TypeError(f"surfel kernels need float32 or float64, got {dtype}")


def _native_load4(F):
    """vec4 load of a record; on CUDA float32 one 16-byte read-only load (records are 16-byte aligned)."""
    vec4 = wp.types.vector(4, F)
    if F == wp.float32:
        snippet = """
#if defined(__CUDA_ARCH__)
    const float4 q = __ldg(reinterpret_cast<const float4*>(a.data) + i);
    return wp::vec_t<4, wp::float32>(q.x, q.y, q.z, q.w);
#else
    return a.data[i];
#endif
"""
    else:
        snippet = "return a.data[i];"

    @wp.func_native(snippet)
    def load4(a: wp.array(dtype=vec4), i: int) -> vec4: ...

    return load4


def _native_store4(F):
    """vec4 store of a record; on CUDA float32 one 16-byte store (records are 16-byte aligned)."""
    vec4 = wp.types.vector(4, F)
    if F == wp.float32:
        snippet = """
#if defined(__CUDA_ARCH__)
    reinterpret_cast<float4*>(a.data)[i] = make_float4(v.c[0], v.c[1], v.c[2], v.c[3]);
#else
    a.data[i] = v;
#endif
"""
    else:
        snippet = "a.data[i] = v;"

    @wp.func_native(snippet)
    def store4(a: wp.array(dtype=vec4), i: int, v: vec4): ...

    return store4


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

    @wp.func
    def tangents_bwd(quat: vec4, scale: vec2, g_tu: vec3, g_tv: vec3) -> tuple[vec4, vec2]:
        """(dL/dquat, dL/dscale) from the world-frame gradients of the scaled tangents s_u t_u, s_v t_v."""
        qlen = wp.length(quat)
        inv = F(1.0) / wp.max(qlen, F(QUAT_EPS))
        qn = quat * inv
        r1, r2 = quat_tangents(qn)
        g_scale = vec2(wp.dot(r1, g_tu), wp.dot(r2, g_tv))
        g1 = g_tu * scale[0]
        g2 = g_tv * scale[1]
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
        return gq, g_scale

    load4 = _native_load4(F)

    store4 = _native_store4(F)

    @wp.func
    def store_splat(rec: wp.array(dtype=vec4), slot: int, P: mat33, aux: aux_t, r: wp.vec4i):
        b = REC * slot
        store4(rec, b, vec4(F(r[0]), F(r[1]), F(r[2]), F(r[3])))
        store4(rec, b + 1, vec4(P[0, 0], P[0, 1], P[0, 2], P[1, 0]))
        store4(rec, b + 2, vec4(P[1, 1], P[1, 2], P[2, 0], P[2, 1]))
        store4(rec, b + 3, vec4(P[2, 2], aux[0], aux[1], aux[4]))
        store4(rec, b + 4, vec4(aux[2], aux[3], F(0.0), F(0.0)))

    @wp.func
    def load_rect(rec: wp.array(dtype=vec4), b: int) -> vec4:
        """Pixel box of the record starting at vec4 index b."""
        return load4(rec, b)

    @wp.func
    def load_splat(rec: wp.array(dtype=vec4), b: int) -> tuple[mat33, aux_t]:
        """(P, aux) of the record starting at vec4 index b."""
        q1 = load4(rec, b + 1)
        q2 = load4(rec, b + 2)
        q3 = load4(rec, b + 3)
        q4 = load4(rec, b + 4)
        P = mat33(q1[0], q1[1], q1[2], q1[3], q2[0], q2[1], q2[2], q2[3], q3[0])
        return P, aux_t(q3[1], q3[2], q4[0], q4[1], q3[3])

    @wp.func
    def in_rect(r: vec4, col: F, row: F) -> bool:
        return col >= r[0] and col <= r[2] and row >= r[1] and row <= r[3]

    return {
        "store_splat": store_splat,
        "load4": load4,
        "store4": store4,
        "load_rect": load_rect,
        "load_splat": load_splat,
        "in_rect": in_rect,
        "quat_tangents": quat_tangents,
        "tangents_bwd": tangents_bwd,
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
    splat_camera, splat_pixel_rect, splat_aux = fn["splat_camera"], fn["splat_pixel_rect"], fn["splat_aux"]
    store_splat, load4, store4 = fn["store_splat"], fn["load4"], fn["store4"]
    module = f"surfel_project_{F.__name__}"

    @wp.kernel(enable_backward=False, module=module)
    def count_splat_tiles_kernel(
        means: wp.array(dtype=vec3), quats: wp.array(dtype=vec4), scales: wp.array(dtype=vec2),
        opacities: wp.array(dtype=F), w2c: wp.array(dtype=mat44), intr: wp.array(dtype=vec4), ortho: int,
        near: F, far: F, width: int, height: int, num_items: int, counts: wp.array(dtype=wp.int32),
        ranges: wp.array2d(dtype=wp.int32), keys: wp.array(dtype=wp.int64), fill: int, sentinel: wp.int64,
    ):
        i = wp.tid()
        # folded in here to save launches: empty tile ranges, padding keys (sort after every real key)
        if i < ranges.shape[0]:
            ranges[i, 0] = 0
            ranges[i, 1] = 0
        if i < fill:
            keys[i] = sentinel
        if i >= num_items:
            return
        N = means.shape[0]
        v = i // N
        n = i - v * N
        view = w2c[v]
        mu = means[n]
        # cheap depth cull first: most surfels of a large field are behind or far away
        mz = view[2, 0] * mu[0] + view[2, 1] * mu[1] + view[2, 2] * mu[2] + view[2, 3]
        if not (mz > near and mz < far):
            counts[i] = 0
            return
        P = splat_camera(mu, quats[n], scales[n], view)
        r = splat_pixel_rect(P, opacities[n], intr[v], ortho, near, far, width, height)
        if r[2] < r[0]:
            counts[i] = 0
            return
        counts[i] = (r[2] // TILE - r[0] // TILE + 1) * (r[3] // TILE - r[1] // TILE + 1)

    @wp.kernel(enable_backward=False, module=module)
    def emit_splat_keys_kernel(
        means: wp.array(dtype=vec3), quats: wp.array(dtype=vec4), scales: wp.array(dtype=vec2),
        opacities: wp.array(dtype=F), w2c: wp.array(dtype=mat44), intr: wp.array(dtype=vec4), ortho: int,
        near: F, far: F, width: int, height: int, tiles_x: int, tiles_per_view: int, depth_base: int,
        depth_bits: int, capacity: int, counts: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32),
        keys: wp.array(dtype=wp.int64), values: wp.array(dtype=wp.int32), slot_rec: wp.array(dtype=vec4),
        slot_id: wp.array(dtype=wp.int32),
    ):
        v, n = wp.tid()
        idx = v * means.shape[0] + n
        count = counts[idx]
        if count == 0:
            return
        slot = offsets[idx] - count  # offsets is the inclusive scan
        if slot >= capacity:  # overflow: nothing past the buffers is written, the caller re-bins
            return
        P = splat_camera(means[n], quats[n], scales[n], w2c[v])
        o = opacities[n]
        K = intr[v]
        r = splat_pixel_rect(P, o, K, ortho, near, far, width, height)
        store_splat(slot_rec, slot, P, splat_aux(P, o, K, ortho), r)
        slot_id[slot] = n
        # near < depth, so the float32 bits of depth are >= those of near (monotone rounding)
        dkey = wp.int64(wp.cast(wp.float32(P[2, 2]), wp.int32) - depth_base)
        k = slot
        for ty in range(r[1] // TILE, r[3] // TILE + 1):
            for tx in range(r[0] // TILE, r[2] // TILE + 1):
                if k < capacity:
                    tile = v * tiles_per_view + ty * tiles_x + tx
                    keys[k] = (wp.int64(tile) << wp.int64(depth_bits)) | dkey
                    values[k] = slot
                k += 1

    @wp.kernel(enable_backward=False, module=module)
    def gather_tile_lists_kernel(
        keys: wp.array(dtype=wp.int64), values: wp.array(dtype=wp.int32), count: int, depth_bits: int,
        num_tiles: int, slot_rec: wp.array(dtype=vec4), slot_id: wp.array(dtype=wp.int32),
        features: wp.array(dtype=F), channels: int, rec_stride: int, ranges: wp.array2d(dtype=wp.int32),
        rec: wp.array(dtype=vec4), rec_slot: wp.array(dtype=wp.int32), grad_slot: wp.array(dtype=vec4),
        grad_width: int,
    ):
        i = wp.tid()
        if grad_slot.shape[0] > 0:  # per-slot gradient records of the backward start at zero
            g4 = grad_width // 4
            for j in range(g4):
                store4(grad_slot, i * g4 + j, vec4())
        shift = wp.int64(depth_bits)
        tile = int(keys[i] >> shift)
        if tile >= num_tiles:  # padding
            return
        if i == 0:
            ranges[tile, 0] = 0
        elif int(keys[i - 1] >> shift) != tile:
            ranges[tile, 0] = i
        if i == count - 1:
            ranges[tile, 1] = count
        elif int(keys[i + 1] >> shift) != tile:
            ranges[tile, 1] = i + 1
        slot = values[i]
        b = rec_stride * i
        for j in range(REC):
            store4(rec, b + j, load4(slot_rec, REC * slot + j))
        # the surfel's features follow (padded to whole vec4): no dependent loads in the rasteriser
        nb = slot_id[slot] * channels
        for q in range(rec_stride - REC):
            f = vec4()
            for c in range(4):
                if 4 * q + c < channels:
                    f[c] = features[nb + 4 * q + c]
            store4(rec, b + REC + q, f)
        rec_slot[i] = slot

    return {
        "count": Launcher(count_splat_tiles_kernel),
        "emit": Launcher(emit_splat_keys_kernel),
        "gather": Launcher(gather_tile_lists_kernel),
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

    def depth_key(self) -> tuple[int, int]:
        """(float32 bits of near, D): depth key = bits(float32 depth) - bits(near) fits D bits."""
        bits = lambda x: struct.unpack("<i", struct.pack("<f", x))[0]  # noqa: E731
        base = bits(max(self.near, 0.0))
        return base, max(1, (bits(min(self.far, 3.0e38)) - base).bit_length())


def grad_width(channels: int) -> int:
    """Per-slot gradient record: dL/dP (9, row-major), dL/dopacity, dL/dfeatures (C), padded to 16 or 32k."""
    m = 10 + channels
    return 16 if m <= 16 else 32 * (-(-m // 32))


@dataclass
class Binning:
    """Sorted per-tile splat lists of one render call (all on the surfels' device).

    Entries [num_keys, capacity) of the key-ordered arrays are padding. Unless binned exactly,
    `num_keys` is None until `resolve()` (on CUDA that waits for the key count copied back
    after the scan, not for the rest of the stream).
    """

    counts: torch.Tensor  # (V * N,) int32 tiles touched by (v, n), 0 if culled
    offsets: torch.Tensor  # (V * N,) int32 inclusive scan of counts; splat slot = offsets - counts
    ranges: torch.Tensor  # (V * tiles_per_view, 2) int32 [start, end) into the key-ordered arrays
    rec: torch.Tensor  # (capacity * rec_stride, 4) records in key order: REC splat vec4, then features
    rec_stride: int  # vec4 per record
    rec_slot: torch.Tensor  # (capacity,) int32 slot of each key's splat (index of its per-slot gradients)
    grad_slot: torch.Tensor | None  # (capacity, grad_width(C)) zeroed gradient records if requested
    capacity: int
    num_keys: int | None
    grad_used: bool = False  # grad_slot holds a backward's sums (it is zero until then)
    _config: tuple = ()
    _pending: tuple | None = field(default=None, repr=False)  # (count readback, event, pool) until resolved

    def resolve(self) -> bool:
        """Read the key count; False if it overflowed the capacity (then the lists are incomplete)."""
        if self._pending is not None:
            host, event, pool = self._pending
            if event is not None:
                wp.synchronize_event(event)
            self.num_keys = int(host[0])
            if pool is not None:
                pool.append((host, event))
            self._pending = None
            _remember_capacity(self._config, self.num_keys, self.capacity)
        return self.num_keys <= self.capacity


_KEY_CAPACITY: dict[tuple, int] = {}  # camera configuration -> key buffer size for its next call
_SORT_SCRATCH: dict[tuple, tuple] = {}  # (device, stream) -> key/value buffers of the radix sort
_READBACK: dict[tuple, list] = {}  # (device, stream) -> free (pinned int32, warp event) pairs


def _round_capacity(n: int) -> int:
    return max(CAPACITY_ROUND, -(-int(n * CAPACITY_SLACK) // CAPACITY_ROUND) * CAPACITY_ROUND)


def _remember_capacity(config: tuple, num_keys: int, capacity: int) -> None:
    # grow past an overflow, shrink when less than half is used; otherwise keep (no reallocation churn)
    if num_keys > capacity or 2 * num_keys < capacity:
        _KEY_CAPACITY[config] = _round_capacity(num_keys)


def _sort_buffers(device, stream, capacity: int, tdev):
    """Key/value buffers of 2 * capacity (the radix sort's double buffer), reused per stream."""
    key = (str(device), stream.cuda_stream if stream is not None else 0)
    buf = _SORT_SCRATCH.get(key)
    if buf is None or buf[0].shape[0] < 2 * capacity:
        n = 2 * _round_capacity(capacity)
        keys = torch.empty(n, dtype=torch.int64, device=tdev)
        values = torch.empty(n, dtype=torch.int32, device=tdev)
        buf = (keys, values, wp.from_torch(keys, requires_grad=False), wp.from_torch(values, requires_grad=False))
        _SORT_SCRATCH[key] = buf
    return buf


def _read_count_async(offsets: torch.Tensor, device, stream) -> tuple:
    """Queue the copy of the key count to the host; (host tensor, event to wait on, pool to return them to)."""
    if not device.is_cuda:
        return offsets[-1:], None, None
    pool = _READBACK.setdefault((str(device), stream.cuda_stream), [])
    host, event = pool.pop() if pool else (torch.empty(1, dtype=torch.int32, pin_memory=True), wp.Event(device))
    host.copy_(offsets[-1:], non_blocking=True)
    stream.record_event(event)
    return host, event, pool


_NO_ARRAY = {}


def _empty(tdev, dtype):
    t = _NO_ARRAY.get((tdev, dtype))
    if t is None:
        t = _NO_ARRAY[(tdev, dtype)] = torch.empty(0, dtype=dtype, device=tdev)
    return t


def bin_splats(means, quats, scales, opacities, features, views: ViewBatch, *, exact: bool = False,
               need_grad: bool = False, ex=None) -> Binning:
    """Project, cull and bin surfels into 16 x 16 tiles of every view; records carry the features.

    Unless `exact` or the camera configuration is new (then the key count is read right after
    the scan, a host sync on CUDA), the key buffers have the remembered capacity and the count
    is read by `resolve()`, to be called after queuing the consumers (the CPU backend takes the
    same path, so that it is tested there). need_grad: allocate zeroed per-slot gradient
    records. ex: (warp device, stream) from engine.kernels.launch.exec_of.
    """
    device, stream = ex if ex is not None else exec_of(means)
    k = _project_kernels(wp_float(means.dtype))
    V, N, C = views.num_views, means.shape[0], features.shape[1]
    tdev, tdt = means.device, means.dtype
    num_tiles = V * views.tiles_per_view
    depth_base, depth_bits = views.depth_key()
    end_bit = depth_bits + max(1, num_tiles.bit_length())
    config = (str(tdev), views.ortho, V, views.width, views.height)
    capacity = _KEY_CAPACITY.get(config)
    padded = capacity is not None and not exact and V * N > 0
    counts = torch.empty(V * N, dtype=torch.int32, device=tdev)
    ranges = torch.empty((num_tiles, 2), dtype=torch.int32, device=tdev)  # zeroed by the count kernel
    if padded:
        keys, values, keys_wp, values_wp = _sort_buffers(device, stream, capacity, tdev)
    geom = [desc(means, 3), desc(quats, 4), desc(scales, 2), desc(opacities), desc(views.w2c, 16),
            desc(views.intr, 4), int(views.ortho), views.near, views.far, views.width, views.height]
    fill = capacity if padded else 0
    k["count"](max(V * N, num_tiles, fill), [
        *geom, V * N, desc(counts), desc2d(ranges), desc(keys if padded else _empty(tdev, torch.int64)), fill,
        (1 << end_bit) - 1], device, stream)
    offsets = torch.cumsum(counts, 0, dtype=torch.int32)
    pending = None
    if padded:
        pending, num_keys = _read_count_async(offsets, device, stream), None
    else:  # one host sync: sizes the buffers exactly
        num_keys = int(offsets[-1].item()) if V * N > 0 else 0
        capacity = num_keys
        _KEY_CAPACITY[config] = _round_capacity(num_keys)
    stride = REC + -(-C // 4)
    rows = max(capacity, 1)
    rec = torch.empty((rows * stride, 4), dtype=tdt, device=tdev)
    rec_slot = torch.empty(rows, dtype=torch.int32, device=tdev)
    gw = grad_width(C)
    grad_slot = torch.empty((rows, gw), dtype=tdt, device=tdev) if need_grad else None
    binning = Binning(counts, offsets, ranges, rec, stride, rec_slot, grad_slot, capacity, num_keys, _config=config,
                      _pending=pending)
    if capacity == 0:
        return binning
    if not padded:  # exact: the sort covers real keys only, no padding needed
        keys, values, keys_wp, values_wp = _sort_buffers(device, stream, capacity, tdev)
    slot_rec = torch.empty((rows * REC, 4), dtype=tdt, device=tdev)
    slot_id = torch.empty(rows, dtype=torch.int32, device=tdev)
    k["emit"]((V, N), [
        *geom, views.tiles_x, views.tiles_per_view, depth_base, depth_bits, capacity, desc(counts), desc(offsets),
        desc(keys), desc(values), desc(slot_rec, 4), desc(slot_id)], device, stream)
    with wp.ScopedStream(stream, sync_enter=False):  # the sort runs on warp's current stream
        wp.utils.radix_sort_pairs(keys_wp, values_wp, capacity, 0, end_bit)
    gs = grad_slot if grad_slot is not None else _empty(tdev, tdt)
    k["gather"](capacity, [
        desc(keys), desc(values), capacity, depth_bits, num_tiles, desc(slot_rec, 4), desc(slot_id), desc(features),
        C, stride, desc2d(ranges), desc(rec, 4), desc(rec_slot), desc(gs, 4), gw], device, stream)
    return binning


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

