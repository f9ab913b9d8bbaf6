"""Splat math of flat Gaussian surfels (2DGS): warp functions and argument structs, per scalar type.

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

`splat_funcs(F)` builds, once per scalar type F (wp.float32 / wp.float64), the `SplatFuncs`
record of warp functions shared by projection (engine.kernels.surfel_project), binning
(surfel_binning) and rasterisation (surfel_raster), and the structs that group kernel
arguments (`Surfels`, `Views`, `TileLists`). The splat record layout (REC vec4 per splat) is defined
here by store_splat / load_splat.
"""

# no `from __future__ import annotations`: warp evaluates kernel annotations against closures

import functools
from dataclasses import dataclass
from typing import Any

import warp as wp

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


@dataclass(frozen=True)
class SplatFuncs:
    """Types, argument structs and warp functions of the splat math for one scalar type F."""

    F: Any  # wp.float32 or wp.float64
    vec2: Any
    vec3: Any
    vec4: Any
    mat33: Any
    mat44: Any
    aux_t: Any  # vector(AUX): per-splat constants (opacity, graze, centre x, y, rho cut-off)
    Surfels: Any  # struct: means, quats, scales, opacities (surfel_api.surfel_args fills it)
    Views: Any  # struct: w2c, intr, ortho, near, far, width, height, tiles_x, tiles_per_view (ViewBatch.args)
    TileLists: Any  # struct: ranges, rec, stride, rec_slot: the sorted per-tile lists (Binning.args)
    quat_tangents: Any  # (q) -> (t_u, t_v) rotation columns of a unit quaternion
    tangents_bwd: Any  # (quat, scale, g_tu, g_tv) -> (g_quat, g_scale)
    splat_camera: Any  # (mean, quat, scale, w2c) -> P
    splat_pixel_rect: Any  # (P, opacity, intr, ortho, near, far, width, height) -> inclusive pixel box
    splat_aux: Any  # (P, opacity, intr, ortho) -> aux_t
    ray_norm_sq: Any  # (intr, ortho, x, y) -> |d|^2 of the pixel ray (1 for ortho)
    eval_splat: Any  # (P, aux, intr, ortho, x, y, d2) -> (alpha, G, depth, use3)
    eval_splat_bwd: Any  # (P, opacity, graze, intr, ortho, x, y, d2, g_alpha, g_depth) -> (g_P, g_opacity)
    load4: Any  # 16-byte record load
    store4: Any  # 16-byte record store
    store_splat: Any  # (rec, slot, P, aux, rect)
    load_rect: Any  # (rec, b) -> pixel box of the record at vec4 index b
    load_splat: Any  # (rec, b) -> (P, aux)
    in_rect: Any  # (box, col, row) -> bool


def _struct(name: str, fields: dict):
    """A warp struct named per scalar type (structs of both types can meet in one process)."""
    cls = type(name, (), {"__annotations__": fields, "__module__": __name__, "__qualname__": name})
    return wp.struct(cls)


@functools.cache
def splat_funcs(F) -> SplatFuncs:
    """The splat math for scalar type F (built once per type)."""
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
    def ray_splat(P: mat33, intr: vec4, ortho: int, x: F, y: F, graze: F,
                  d2: F) -> tuple[vec3, vec3, vec3, vec3, F, F, F]:
        """The ray-splat terms eval_splat and eval_splat_bwd share: (homogeneous row wr, the pixel's two
        planes a and b, c = a x b, q3 = |c.xy|^2, w2 = c.z^2, rho3: the intersection's squared radius,
        RHO3_MAX where the ray grazes the splat (w2 <= graze * d2) or misses its support)."""
        wr = homog_row(P, ortho)
        a = intr[0] * P[0] + (intr[2] - x) * wr
        b = intr[1] * P[1] + (intr[3] - y) * wr
        c = wp.cross(a, b)
        q3 = c[0] * c[0] + c[1] * c[1]
        w2 = c[2] * c[2]
        rho3 = F(RHO3_MAX)
        if w2 > graze * d2 and w2 * F(RHO3_MAX) > q3:
            rho3 = q3 / w2
        return wr, a, b, c, q3, w2, rho3

    @wp.func
    def eval_splat(P: mat33, aux: aux_t, intr: vec4, ortho: int, x: F, y: F, d2: F) -> tuple[F, F, F, int]:
        """(alpha before the 1/255 cut (0 if surely below), G, depth, 1 if the ray-splat intersection is used).

        aux = splat_aux(P, opacity, intr, ortho), d2 = ray_norm_sq(intr, ortho, x, y) (hoisted by the callers).
        """
        wr, a, b, c, q3, w2, rho3 = ray_splat(P, intr, ortho, x, y, aux[1], d2)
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
        wr, a, b, c, q3, w2, rho3 = ray_splat(P, intr, ortho, x, y, graze, d2)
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

    surfels = _struct(f"Surfels_{F.__name__}", {
        "means": wp.array(dtype=vec3), "quats": wp.array(dtype=vec4), "scales": wp.array(dtype=vec2),
        "opacities": wp.array(dtype=F)})
    views = _struct(f"Views_{F.__name__}", {
        "w2c": wp.array(dtype=mat44), "intr": wp.array(dtype=vec4), "ortho": int, "near": F, "far": F,
        "width": int, "height": int, "tiles_x": int, "tiles_per_view": int})
    lists = _struct(f"TileLists_{F.__name__}", {
        "ranges": wp.array2d(dtype=wp.int32), "rec": wp.array(dtype=vec4), "stride": int,
        "rec_slot": wp.array(dtype=wp.int32)})
    return SplatFuncs(
        F=F, vec2=vec2, vec3=vec3, vec4=vec4, mat33=mat33, mat44=mat44, aux_t=aux_t, Surfels=surfels, Views=views,
        TileLists=lists,
        quat_tangents=quat_tangents, tangents_bwd=tangents_bwd, splat_camera=splat_camera,
        splat_pixel_rect=splat_pixel_rect, splat_aux=splat_aux, ray_norm_sq=ray_norm_sq, eval_splat=eval_splat,
        eval_splat_bwd=eval_splat_bwd, load4=load4, store4=store4, store_splat=store_splat, load_rect=load_rect,
        load_splat=load_splat, in_rect=in_rect)
