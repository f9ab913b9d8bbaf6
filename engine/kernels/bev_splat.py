"""LSS splat: depth distributions x context features, sum-pooled into BEV cells, in warp.

Shapes (B batch, N cameras, D depth bins, h x w feature cells per camera, C channels,
H x W BEV cells):
- depth_prob (B, N, D, h, w): weight of depth bin k of feature cell (i, j) (LSS: softmax over D);
- context (B, N, C, h, w): the features of feature cell (i, j);
- cells (B, N, D, h, w) integer: flat BEV cell index row * W + col of bin k of cell (i, j);
  entries outside [0, H W) (-1 by convention) are dropped.
out (B, C, H, W) at BEV cell q of sample b = the sum over (n, k, i, j) with cells == q of
depth_prob[b, n, k, i, j] * context[b, n, :, i, j].

The outer product depth_prob x context (B N D h w C values: 150 MB for the MapTRv2 R50
preset at batch 1, and as much again for its gradient) is never stored. The forward runs a
thread per (camera cell, channel) on CUDA (per camera cell on the CPU, whose launches are
serial) that loops over the D bins and atomically adds into a channel-last (B, H W, C)
accumulator (on CUDA consecutive threads hit consecutive channels of one cell). The
hand-written backward gathers the BEV gradient g back without atomics:
grad_context[p, c] = sum_k depth_prob[k, p] g[cell_k, c] (threads as in the forward)
and grad_prob[k, p] = sum_c g[cell_k, c] context[p, c] (a thread per (bin, camera cell)).
On CUDA the forward's atomics add in any order, so values differ between runs by float
rounding, as torch's index_add_ does; the backward is deterministic.

Layers (as every differentiable kernel here): `splat_bev` validates inputs, promotes them
to float32 at least (float64 stays) and makes them contiguous, the autograd Function
`_SplatBevFn` launches the kernels on the tensors' device and torch's current stream, and
`_splat_bev` is the pure-torch twin (the materialising index_add_ of LSS, memory O(B N D h w C)).
float32 and float64 run through the same generic kernels.
"""

from __future__ import annotations

import functools

import torch
import warp as wp
from torch.autograd.function import once_differentiable

from engine.kernels.launch import Launcher, desc_nd, device_of, exec_of

# The backward is hand-written: skip warp's adjoint code generation (faster compiles).
wp.set_module_options({"enable_backward": False})


@wp.kernel
def splat_bev_fwd_kernel(
    prob: wp.array3d(dtype=wp.Float),  # (B N, D, h w)
    context: wp.array3d(dtype=wp.Float),  # (B N, h w, C) channel-last
    cells: wp.array3d(dtype=wp.int32),  # (B N, D, h w)
    cameras: int,
    block: int,  # channels per thread
    out: wp.array3d(dtype=wp.Float),  # (B, H W, C), accumulated
):
    bn, p, j = wp.tid()
    b = bn // cameras
    num_cells = out.shape[1]
    c0 = j * block
    c1 = wp.min(c0 + block, context.shape[2])
    for k in range(prob.shape[1]):
        q = cells[bn, k, p]
        if q >= 0 and q < num_cells:
            w = prob[bn, k, p]
            for c in range(c0, c1):
                wp.atomic_add(out, b, q, c, w * context[bn, p, c])


@wp.kernel
def splat_bev_bwd_context_kernel(
    prob: wp.array3d(dtype=wp.Float),  # (B N, D, h w)
    cells: wp.array3d(dtype=wp.int32),  # (B N, D, h w)
    cameras: int,
    block: int,  # channels per thread
    grad_out: wp.array3d(dtype=wp.Float),  # (B, H W, C) channel-last
    grad_context: wp.array3d(dtype=wp.Float),  # (B N, h w, C) channel-last
):
    bn, p, j = wp.tid()
    b = bn // cameras
    num_cells = grad_out.shape[1]
    c0 = j * block
    for c in range(c0, wp.min(c0 + block, grad_context.shape[2])):
        acc = type(grad_context[bn, p, c])(0.0)  # the dtype only; the element is written below
        for k in range(prob.shape[1]):
            q = cells[bn, k, p]
            if q >= 0 and q < num_cells:
                acc += prob[bn, k, p] * grad_out[b, q, c]
        grad_context[bn, p, c] = acc


@wp.kernel
def splat_bev_bwd_prob_kernel(
    context: wp.array3d(dtype=wp.Float),  # (B N, h w, C) channel-last
    cells: wp.array3d(dtype=wp.int32),  # (B N, D, h w)
    cameras: int,
    grad_out: wp.array3d(dtype=wp.Float),  # (B, H W, C) channel-last
    grad_prob: wp.array3d(dtype=wp.Float),  # (B N, D, h w)
):
    bn, k, p = wp.tid()
    b = bn // cameras
    q = cells[bn, k, p]
    acc = type(grad_prob[bn, k, p])(0.0)  # the dtype only; the element is written below
    if q >= 0 and q < grad_out.shape[1]:
        for c in range(context.shape[2]):
            acc += grad_out[b, q, c] * context[bn, p, c]
    grad_prob[bn, k, p] = acc


def _channel_block(device, channels: int) -> int:
    # CUDA: a thread per channel, so a warp's atomics / loads hit consecutive addresses of one
    # cell. CPU (serial): a thread per camera cell, so the per-thread cost is paid once per row.
    return 1 if device.is_cuda else max(channels, 1)


@functools.cache
def _overloads(dtype: torch.dtype) -> tuple[Launcher, Launcher, Launcher]:
    """Launchers of the concrete (forward, backward context, backward prob) kernels for a dtype."""
    a3 = wp.array3d(dtype=wp.float64 if dtype == torch.float64 else wp.float32)
    fwd = wp.overload(splat_bev_fwd_kernel, {"prob": a3, "context": a3, "out": a3})
    bwd_context = wp.overload(splat_bev_bwd_context_kernel, {"prob": a3, "grad_out": a3, "grad_context": a3})
    bwd_prob = wp.overload(splat_bev_bwd_prob_kernel, {"context": a3, "grad_out": a3, "grad_prob": a3})
    return Launcher(fwd), Launcher(bwd_context), Launcher(bwd_prob)


def _launch(kernel: Launcher, dim: tuple[int, ...], args: list[object], like: torch.Tensor) -> None:
    if min(dim) == 0:
        return
    kernel(dim, [desc_nd(a) if isinstance(a, torch.Tensor) else a for a in args], *exec_of(like))


class _SplatBevFn(torch.autograd.Function):
    """prob (B N, D, P), context (B N, P, C) channel-last, cells (B N, D, P) int32 -> (B, H W, C)."""

    @staticmethod
    def forward(ctx, prob, context, cells, batch, num_cells):
        bn, _, p = prob.shape
        cameras = bn // max(batch, 1)
        out = torch.zeros((batch, num_cells, context.shape[2]), dtype=prob.dtype, device=prob.device)
        fwd, _, _ = _overloads(prob.dtype)
        c = context.shape[2]
        block = _channel_block(device_of(prob), c)
        _launch(fwd, (bn, p, -(-c // block)), [prob, context, cells, cameras, block, out], prob)
        ctx.save_for_backward(prob, context, cells)
        ctx.cameras = cameras
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        prob, context, cells = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        _, bwd_context, bwd_prob = _overloads(prob.dtype)
        grad_prob = grad_context = None
        if ctx.needs_input_grad[0]:
            grad_prob = torch.empty_like(prob)
            _launch(bwd_prob, tuple(prob.shape), [context, cells, ctx.cameras, grad_out, grad_prob], prob)
        if ctx.needs_input_grad[1]:
            grad_context = torch.empty_like(context)
            bn, p, c = context.shape
            block = _channel_block(device_of(prob), c)
            args = [prob, cells, ctx.cameras, block, grad_out, grad_context]
            _launch(bwd_context, (bn, p, -(-c // block)), args, prob)
        return grad_prob, grad_context, None, None, None


def _check_inputs(depth_prob, context, cells, shape) -> tuple[int, int]:
    for name, t in (("depth_prob", depth_prob), ("context", context), ("cells", cells)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if t.ndim != 5:
            raise ValueError(f"{name} must have 5 dimensions (B, N, ., h, w), got shape {tuple(t.shape)}")
    for name, t in (("depth_prob", depth_prob), ("context", context)):
        if not t.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got {t.dtype}")
    if cells.is_floating_point() or cells.is_complex() or cells.dtype == torch.bool:
        raise TypeError(f"cells must be an integer tensor, got {cells.dtype}")
    b, n, _, h, w = context.shape
    if depth_prob.shape[:2] != (b, n) or depth_prob.shape[3:] != (h, w):
        raise ValueError(
            f"depth_prob must have shape (B, N, D, h, w) = ({b}, {n}, D, {h}, {w}) like context "
            f"(B, N, C, h, w), got {tuple(depth_prob.shape)}"
        )
    if cells.shape != depth_prob.shape:
        raise ValueError(f"cells must have depth_prob's shape {tuple(depth_prob.shape)}, got {tuple(cells.shape)}")
    for name, t in (("context", context), ("cells", cells)):
        if t.device != depth_prob.device:
            raise ValueError(f"{name} must be on depth_prob's device {depth_prob.device}, got {t.device}")
    if len(shape) != 2 or any(int(s) != s or s < 1 for s in shape):
        raise ValueError(f"shape must be (H, W) positive integers, got {tuple(shape)}")
    return int(shape[0]), int(shape[1])


def _splat_dtype(depth_prob: torch.Tensor, context: torch.Tensor) -> torch.dtype:
    # float32 at least: half-precision sums over thousands of frustum points would lose the small ones
    return torch.promote_types(torch.promote_types(depth_prob.dtype, context.dtype), torch.float32)


def splat_bev(
    depth_prob: torch.Tensor, context: torch.Tensor, cells: torch.Tensor, shape: tuple[int, int]
) -> torch.Tensor:
    """Sum-pool depth_prob (B, N, D, h, w) x context (B, N, C, h, w) into (B, C, H, W) at `cells`.

    Differentiable in depth_prob and context (hand-written backward); runs on their device
    without host synchronisation. Accumulates in float32 at least (float64 stays); the
    result has that dtype.
    """
    height, width = _check_inputs(depth_prob, context, cells, shape)
    b, n, c, h, w = context.shape
    d = depth_prob.shape[2]
    dt = _splat_dtype(depth_prob, context)
    prob = depth_prob.to(dt).reshape(b * n, d, h * w).contiguous()
    ctx_last = context.to(dt).permute(0, 1, 3, 4, 2).reshape(b * n, h * w, c).contiguous()
    cells32 = cells.to(torch.int32).reshape(b * n, d, h * w).contiguous()
    out = _SplatBevFn.apply(prob, ctx_last, cells32, b, height * width)
    return out.view(b, height, width, c).permute(0, 3, 1, 2).contiguous()


def _splat_bev(
    depth_prob: torch.Tensor, context: torch.Tensor, cells: torch.Tensor, shape: tuple[int, int]
) -> torch.Tensor:
    """Pure-torch twin of `splat_bev`: the (B, N, D, h, w, C) outer product, then index_add_.

    Dropped points go to a discarded extra row, which keeps the shapes static (no boolean
    indexing, no host sync on CUDA).
    """
    height, width = _check_inputs(depth_prob, context, cells, shape)
    b, n, c, h, w = context.shape
    num_cells = height * width
    dt = _splat_dtype(depth_prob, context)
    feats = depth_prob.to(dt)[..., None] * context.to(dt).permute(0, 1, 3, 4, 2)[:, :, None]  # (B, N, D, h, w, C)
    batch = torch.arange(b, device=cells.device).view(b, 1, 1, 1, 1) * num_cells
    keep = (cells >= 0) & (cells < num_cells)
    index = torch.where(keep, cells.long() + batch, torch.full_like(cells, b * num_cells, dtype=torch.long))
    out = feats.new_zeros(b * num_cells + 1, c).index_add_(0, index.reshape(-1), feats.reshape(-1, c))
    return out[:-1].view(b, height, width, c).permute(0, 3, 1, 2).contiguous()
