"""Soft rasterisation of polylines and polygons onto a 2D grid (MapVR-style), in warp.

Coordinates are continuous *pixel* coordinates (row, col): pixel (r, c) covers
[r, r+1) x [c, c+1) and its centre is (r + 0.5, c + 0.5), as in BevGrid. Callers
holding normalised or metric points convert them first (mapping.train.losses_raster).

For element m with points P_0..P_{L-1} and d the distance from a pixel centre to
the element's edges (in pixels):
- polyline (is_polygon False): edges P_k -> P_{k+1}, k < L-1; value exp(-d^2 / tau_line).
- polygon (is_polygon True): the ring P_0 -> ... -> P_{L-1} -> P_0 (a closed input
  with P_{L-1} == P_0 adds a zero-length edge, which is harmless); value
  sigmoid(s d^2 / tau_polygon) with s = +1 inside (even-odd rule), -1 outside.
tau is in squared pixels. d is the minimum over edges; its gradient flows to the
nearest edge (the first one on exact ties; ties at a shared vertex give the same
gradient either way). Zero-length edges are the distance to their point. An element
switched off by `active` renders as zeros at almost no cost and gets no gradient (the
padding of static-shape batches).

Layers (as every differentiable kernel here): `soft_raster` validates inputs, the
autograd Function `_SoftRasterFn` launches the forward / hand-written backward kernels
on the tensor's device and torch's current stream, and `_soft_raster` is the pure-torch
twin used by tests and benchmarks. float32 and float64 run through the same generic
kernels.
"""

from __future__ import annotations

import functools
from typing import Any

import torch
import warp as wp
from torch.autograd.function import once_differentiable

from engine.kernels.launch import Launcher, desc_nd, exec_of

# The backward is hand-written: skip warp's adjoint code generation (faster compiles).
wp.set_module_options({"enable_backward": False})


@wp.func
def _sigmoid(z: Any):
    # stable for both signs: never exp of a large positive argument
    one = type(z)(1.0)
    if z >= type(z)(0.0):
        return one / (one + wp.exp(-z))
    e = wp.exp(z)
    return e / (one + e)


@wp.func
def _edge_param(pr: Any, pc: Any, ar: Any, ac: Any, br: Any, bc: Any):
    """Clamped projection parameter t of the pixel centre onto edge a -> b (0 for a point edge)."""
    zero = type(pr)(0.0)
    er = br - ar
    ec = bc - ac
    len2 = er * er + ec * ec
    t = zero
    if len2 > zero:
        t = wp.clamp(((pr - ar) * er + (pc - ac) * ec) / len2, zero, type(pr)(1.0))
    return t


@wp.func
def _edge_d2(pr: Any, pc: Any, ar: Any, ac: Any, br: Any, bc: Any, t: Any):
    dr = pr - (ar + t * (br - ar))
    dc = pc - (ac + t * (bc - ac))
    return dr * dr + dc * dc


@wp.func
def _crosses(pr: Any, pc: Any, ar: Any, ac: Any, br: Any, bc: Any):
    """Does the ray from the pixel centre towards +col cross edge a -> b (even-odd rule)?"""
    if (ar > pr) != (br > pr):
        x = ac + (pr - ar) * (bc - ac) / (br - ar)
        if pc < x:
            return True
    return False


@wp.func
def _nearest_edge(points: wp.array3d(dtype=Any), m: int, n_edges: int, pr: Any, pc: Any):
    """(edge index, its t, min squared distance, inside flag) of element m at a pixel centre."""
    L = points.shape[1]
    best_k = int(0)
    best_t = type(pr)(0.0)
    best_d2 = type(pr)(0.0)
    inside = bool(False)
    for k in range(n_edges):
        k1 = k + 1
        if k1 == L:
            k1 = 0
        ar = points[m, k, 0]
        ac = points[m, k, 1]
        br = points[m, k1, 0]
        bc = points[m, k1, 1]
        t = _edge_param(pr, pc, ar, ac, br, bc)
        d2 = _edge_d2(pr, pc, ar, ac, br, bc, t)
        if k == 0 or d2 < best_d2:
            best_k = k
            best_t = t
            best_d2 = d2
        if _crosses(pr, pc, ar, ac, br, bc):
            inside = not inside
    return best_k, best_t, best_d2, inside


@wp.kernel
def soft_raster_fwd_kernel(
    points: wp.array3d(dtype=wp.Float),  # (M, L, 2) (row, col) pixels
    is_polygon: wp.array(dtype=wp.int32),  # (M,) 1 polygon, 0 polyline, -1 inactive (zeros)
    tau_line: wp.Float,
    tau_polygon: wp.Float,
    out: wp.array3d(dtype=wp.Float),  # (M, H, W)
):
    m, r, c = wp.tid()
    if is_polygon[m] < 0:
        out[m, r, c] = type(tau_line)(0.0)
        return
    pr = type(tau_line)(float(r) + 0.5)
    pc = type(tau_line)(float(c) + 0.5)
    polygon = is_polygon[m] != 0
    n_edges = points.shape[1] - 1
    if polygon:
        n_edges = points.shape[1]
    k, t, d2, inside = _nearest_edge(points, m, n_edges, pr, pc)
    if polygon:
        s = d2 / tau_polygon
        if not inside:
            s = -s
        out[m, r, c] = _sigmoid(s)
    else:
        out[m, r, c] = wp.exp(-d2 / tau_line)


@wp.kernel
def soft_raster_bwd_kernel(
    points: wp.array3d(dtype=wp.Float),
    is_polygon: wp.array(dtype=wp.int32),
    tau_line: wp.Float,
    tau_polygon: wp.Float,
    grad_out: wp.array3d(dtype=wp.Float),  # (M, H, W)
    grad_points: wp.array3d(dtype=wp.Float),  # (M, L, 2), accumulated
):
    m, r, c = wp.tid()
    g = grad_out[m, r, c]
    zero = type(tau_line)(0.0)
    if g == zero or is_polygon[m] < 0:
        return
    pr = type(tau_line)(float(r) + 0.5)
    pc = type(tau_line)(float(c) + 0.5)
    L = points.shape[1]
    polygon = is_polygon[m] != 0
    n_edges = L - 1
    if polygon:
        n_edges = L
    k, t, d2, inside = _nearest_edge(points, m, n_edges, pr, pc)
    one = type(tau_line)(1.0)
    dv = zero  # d value / d (d^2)
    if polygon:
        sign = one
        if not inside:
            sign = -one
        v = _sigmoid(sign * d2 / tau_polygon)
        dv = v * (one - v) * sign / tau_polygon
    else:
        dv = -wp.exp(-d2 / tau_line) / tau_line
    gd = g * dv
    # far from the element the value saturates (exactly 0 derivative): skip the atomics
    if gd == zero:
        return
    k1 = k + 1
    if k1 == L:
        k1 = 0
    ar = points[m, k, 0]
    ac = points[m, k, 1]
    br = points[m, k1, 0]
    bc = points[m, k1, 1]
    # d^2 = |p - q|^2, q = a + t (b - a); at the optimal t the t-derivative vanishes
    # (or t is clamped), so d d^2 / d a = -2 (1 - t) (p - q) and d d^2 / d b = -2 t (p - q).
    two = type(tau_line)(2.0)
    dr = pr - (ar + t * (br - ar))
    dc = pc - (ac + t * (bc - ac))
    wa = -two * (one - t) * gd
    wb = -two * t * gd
    wp.atomic_add(grad_points, m, k, 0, wa * dr)
    wp.atomic_add(grad_points, m, k, 1, wa * dc)
    wp.atomic_add(grad_points, m, k1, 0, wb * dr)
    wp.atomic_add(grad_points, m, k1, 1, wb * dc)


@functools.cache
def _overloads(dtype: torch.dtype):
    """Launchers of the concrete (forward, backward) kernels for a dtype (bare descriptors need a
    concrete overload: a generic kernel resolves its types from warp arrays)."""
    f = wp.float64 if dtype == torch.float64 else wp.float32
    a3 = wp.array3d(dtype=f)
    fwd = wp.overload(soft_raster_fwd_kernel, {"points": a3, "tau_line": f, "tau_polygon": f, "out": a3})
    bwd = wp.overload(
        soft_raster_bwd_kernel, {"points": a3, "tau_line": f, "tau_polygon": f, "grad_out": a3, "grad_points": a3}
    )
    return Launcher(fwd), Launcher(bwd)


class _SoftRasterFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points, is_polygon, height, width, tau_line, tau_polygon):
        out = torch.empty((points.shape[0], height, width), dtype=points.dtype, device=points.device)
        ctx.save_for_backward(points, is_polygon)
        ctx.taus = (tau_line, tau_polygon)
        if out.numel() == 0:
            return out
        fwd, _ = _overloads(points.dtype)
        fwd(tuple(out.shape), [desc_nd(points), desc_nd(is_polygon), tau_line, tau_polygon, desc_nd(out)],
            *exec_of(points))
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        points, is_polygon = ctx.saved_tensors
        grad_points = torch.zeros_like(points)
        if grad_out.numel() > 0:
            _, bwd = _overloads(points.dtype)
            grad_out = grad_out.contiguous()  # held here: a descriptor does not keep its tensor alive
            bwd(tuple(grad_out.shape), [desc_nd(points), desc_nd(is_polygon), *ctx.taus, desc_nd(grad_out),
                                        desc_nd(grad_points)], *exec_of(points))
        return grad_points, None, None, None, None, None


def _check_inputs(points, is_polygon, shape, tau_line, tau_polygon, active=None) -> tuple[int, int]:
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"points must be a torch.Tensor, got {type(points).__name__}")
    if points.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"points must be float32 or float64, got {points.dtype}")
    if points.ndim != 3 or points.shape[2] != 2 or points.shape[1] < 2:
        raise ValueError(f"points must have shape (M, L>=2, 2), got {tuple(points.shape)}")
    if not isinstance(is_polygon, torch.Tensor) or is_polygon.dtype != torch.bool:
        got = is_polygon.dtype if isinstance(is_polygon, torch.Tensor) else type(is_polygon).__name__
        raise TypeError(f"is_polygon must be a bool torch.Tensor, got {got}")
    if is_polygon.shape != (points.shape[0],):
        raise ValueError(f"is_polygon must have shape ({points.shape[0]},), got {tuple(is_polygon.shape)}")
    if is_polygon.device != points.device:
        raise ValueError(f"is_polygon must be on points' device {points.device}, got {is_polygon.device}")
    if active is not None:
        if not isinstance(active, torch.Tensor) or active.dtype != torch.bool or active.shape != is_polygon.shape:
            raise ValueError(f"active must be a bool tensor of shape ({points.shape[0]},)")
        if active.device != points.device:
            raise ValueError(f"active must be on points' device {points.device}, got {active.device}")
    if len(shape) != 2 or any(int(s) != s or s < 1 for s in shape):
        raise ValueError(f"shape must be (H, W) positive integers, got {tuple(shape)}")
    for name, tau in (("tau_line", tau_line), ("tau_polygon", tau_polygon)):
        if not tau > 0:
            raise ValueError(f"{name} must be > 0 (squared pixels), got {tau}")
    return int(shape[0]), int(shape[1])


def soft_raster(
    points: torch.Tensor,
    is_polygon: torch.Tensor,
    shape: tuple[int, int],
    tau_line: float = 2.0,
    tau_polygon: float = 4.0,
    active: torch.Tensor | None = None,
) -> torch.Tensor:
    """Soft rasters (M, H, W) of M elements (M, L, 2) in (row, col) pixel coordinates.

    Differentiable in `points` (hand-written backward); runs on points' device. active (M,)
    bool: elements left out render as zeros (and get zero gradient); None: all.
    """
    height, width = _check_inputs(points, is_polygon, shape, tau_line, tau_polygon, active)
    mode = is_polygon.to(torch.int32)
    if active is not None:
        mode = torch.where(active, mode, torch.full_like(mode, -1))
    return _SoftRasterFn.apply(points.contiguous(), mode.contiguous(), height, width, float(tau_line), float(tau_polygon))


def _soft_raster(
    points: torch.Tensor,
    is_polygon: torch.Tensor,
    shape: tuple[int, int],
    tau_line: float = 2.0,
    tau_polygon: float = 4.0,
    active: torch.Tensor | None = None,
) -> torch.Tensor:
    """Pure-torch twin of `soft_raster` (same values and gradients; memory O(M H W L))."""
    height, width = _check_inputs(points, is_polygon, shape, tau_line, tau_polygon, active)
    m, n, _ = points.shape
    dt, dev = points.dtype, points.device
    rr, cc = torch.meshgrid(
        torch.arange(height, dtype=dt, device=dev) + 0.5, torch.arange(width, dtype=dt, device=dev) + 0.5, indexing="ij"
    )
    p = torch.stack([rr.reshape(-1), cc.reshape(-1)], -1)[None, :, None, :]  # (1, HW, 1, 2)
    a = points[:, None, :, :]  # (M, 1, L, 2): edge k runs P_k -> P_{k+1 mod L}
    b = torch.roll(points, -1, dims=1)[:, None, :, :]
    e = b - a
    len2 = (e * e).sum(-1)
    has_len = len2 > 0
    t = torch.where(has_len, ((p - a) * e).sum(-1) / torch.where(has_len, len2, torch.ones_like(len2)), 0.0)
    t = t.clamp(0.0, 1.0)
    diff = p - (a + t[..., None] * e)
    d2 = (diff * diff).sum(-1)  # (M, HW, L)
    edge_ok = is_polygon[:, None] | (torch.arange(n, device=dev) < n - 1)[None, :]  # (M, L)
    d2 = torch.where(edge_ok[:, None, :], d2, torch.full_like(d2, float("inf")))
    dmin = d2.min(-1).values  # (M, HW)
    with torch.no_grad():
        ar, ac, br, bc = a[..., 0], a[..., 1], b[..., 0], b[..., 1]
        pr, pc = p[..., 0], p[..., 1]
        straddle = (ar > pr) != (br > pr)
        x = ac + (pr - ar) * (bc - ac) / torch.where(straddle, br - ar, torch.ones_like(br))
        crossing = straddle & (pc < x) & edge_ok[:, None, :]
        inside = crossing.sum(-1) % 2 == 1
    line = torch.exp(-dmin / tau_line)
    poly = torch.sigmoid(torch.where(inside, dmin, -dmin) / tau_polygon)
    out = torch.where(is_polygon[:, None], poly, line)
    if active is not None:
        out = out * active[:, None].to(dt)
    return out.reshape(m, height, width)
