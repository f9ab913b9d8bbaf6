"""Tile binning of surfels: per-tile splat lists sorted by depth, in key-ordered records.

Count the 16 x 16 tiles each (view, surfel) touches (engine.kernels.surfel_project),
inclusive scan, emit one key per touched tile, key = (view * tiles_per_view + tile) << D |
(float32 bits of centre depth - float32 bits of near) (near < depth < far, so the offset
sorts like the depth and fits D = bit_length(bits(far) - bits(near)) bits), stable radix
sort of the tile + D low bits, then one pass over the sorted keys writes per-tile
[start, end) and gathers every key's splat record (pixel rect, P, per-splat constants) into
key order, so the rasteriser reads contiguous records without an indirection. The splat of
(v, n) is computed once, at slot = first key index of (v, n); gradients are accumulated per
slot. Equal keys keep slot order, i.e. ascending surfel index.

Key capacity: the key buffers are sized by a capacity remembered per camera configuration
(CUDA: no host sync before the sort; unused entries hold a sentinel key that sorts last);
the true key count is read back once the caller has queued the rasteriser, and an overflow
re-bins with the exact count (`Binning.resolve`). Inside `deferred_key_checks()` (CUDA graph
capture) nothing is read back: the remembered capacity is used as is and each binning
registers a `KeyCheck` that the caller evaluates after running what it captured.
"""

# no `from __future__ import annotations`: warp evaluates kernel annotations against closures

import contextlib
import functools
import threading
from dataclasses import dataclass, field

import torch
import warp as wp

from engine.kernels.launch import Launcher, StructArgs, desc, desc2d, exec_of, wp_float
from engine.kernels.surfel_api import ViewBatch, surfel_args
from engine.kernels.surfel_math import REC, splat_funcs
from engine.kernels.surfel_project import count_tiles, emit_keys

CAPACITY_SLACK = 1.25  # key buffers are sized 25 % above the last count of the same camera setup
CAPACITY_ROUND = 4096


def grad_width(channels: int) -> int:
    """Per-slot gradient record: dL/dP (9, row-major), dL/dopacity, dL/dfeatures (C), padded to 16 or 32k."""
    m = 10 + channels
    return 16 if m <= 16 else 32 * (-(-m // 32))


@functools.cache
def _gather_kernel(F) -> Launcher:
    fn = splat_funcs(F)
    vec4, load4, store4 = fn.vec4, fn.load4, fn.store4

    @wp.kernel(enable_backward=False, module=f"surfel_binning_{F.__name__}")
    def gather_tile_lists_kernel(
        lists: fn.TileLists, keys: wp.array(dtype=wp.int64), values: wp.array(dtype=wp.int32), count: int,
        depth_bits: int, num_tiles: int, slot_rec: wp.array(dtype=vec4), slot_id: wp.array(dtype=wp.int32),
        features: wp.array(dtype=F), channels: int, grad_slot: wp.array(dtype=vec4), grad_width: int,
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
        ranges = lists.ranges
        if i == 0:
            ranges[tile, 0] = 0
        elif int(keys[i - 1] >> shift) != tile:
            ranges[tile, 0] = i
        if i == count - 1:
            ranges[tile, 1] = count
        elif int(keys[i + 1] >> shift) != tile:
            ranges[tile, 1] = i + 1
        slot = values[i]
        rec_stride = lists.stride
        rec = lists.rec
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
        lists.rec_slot[i] = slot

    return Launcher(gather_tile_lists_kernel)


@dataclass(frozen=True)
class KeyCheck:
    """A deferred binning's overflow test: the scan's last entry is the key count."""

    offsets: torch.Tensor  # (V * N,) int32 inclusive scan of the tile counts
    capacity: int
    config: tuple  # the camera configuration (ViewBatch.config) whose capacity to grow

    def num_keys(self) -> torch.Tensor:
        """(1,) int32 on the device: the key count this binning needed."""
        return self.offsets[-1:]


@dataclass
class Binning:
    """Sorted per-tile splat lists of one render call (all on the surfels' device).

    Entries [num_keys, capacity) of the key-ordered arrays are padding. Unless binned exactly,
    `num_keys` is None until `resolve()` (on CUDA that waits for the key count copied back
    after the scan, not for the rest of the stream); deferred binnings (`deferred_key_checks`)
    never learn it.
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
    deferred: bool = False  # the key count is checked by the caller (KeyCheck), not here
    _config: tuple = ()
    _pending: tuple | None = field(default=None, repr=False)  # (count readback, event, pool) until resolved

    def resolve(self) -> bool:
        """Read the key count; False if it overflowed the capacity (then the lists are incomplete)."""
        if self.deferred:
            return True
        if self._pending is not None:
            host, event, pool = self._pending
            if event is not None:
                wp.synchronize_event(event)
            self.num_keys = int(host[0])
            if pool is not None:
                pool.append((host, event))
            self._pending = None
            remember_capacity(self._config, self.num_keys, self.capacity)
        return self.num_keys <= self.capacity

    def args(self) -> StructArgs:
        """The `TileLists` struct argument of the raster kernels."""
        return StructArgs(splat_funcs(wp_float(self.rec.dtype)).TileLists, ranges=desc2d(self.ranges),
                          rec=desc(self.rec, 4), stride=self.rec_stride, rec_slot=desc(self.rec_slot))


_KEY_CAPACITY: dict[tuple, int] = {}  # camera configuration -> key buffer size for its next call
_SORT_SCRATCH: dict[tuple, tuple] = {}  # (device, stream) -> key/value buffers of the radix sort
_READBACK: dict[tuple, list] = {}  # (device, stream) -> free (pinned int32, warp event) pairs
_DEFERRED = threading.local()  # .checks: the KeyCheck list of an active deferred_key_checks()


def round_capacity(n: int) -> int:
    """The key buffer size for a count of n: CAPACITY_SLACK above it, in whole CAPACITY_ROUND blocks."""
    return max(CAPACITY_ROUND, -(-int(n * CAPACITY_SLACK) // CAPACITY_ROUND) * CAPACITY_ROUND)


def remember_capacity(config: tuple, num_keys: int, capacity: int) -> None:
    """After a call of `capacity` that needed `num_keys`: grow past an overflow, shrink when less than
    half is used; otherwise keep (no reallocation churn)."""
    if num_keys > capacity or 2 * num_keys < capacity:
        _KEY_CAPACITY[config] = round_capacity(num_keys)


def key_capacity(config: tuple) -> int | None:
    """The key buffer size the next binning of this camera configuration uses (None: not seen yet)."""
    return _KEY_CAPACITY.get(config)


def reserve_capacity(config: tuple, capacity: int) -> None:
    """Make the next binnings of this camera configuration use at least `capacity` keys (whole blocks)."""
    blocks = -(-int(capacity) // CAPACITY_ROUND) * CAPACITY_ROUND
    _KEY_CAPACITY[config] = max(_KEY_CAPACITY.get(config, 0), blocks)


@contextlib.contextmanager
def deferred_key_checks():
    """Bin without reading the key count back (for CUDA graph capture); yields the list of KeyChecks.

    Every binning inside must find a remembered capacity for its camera configuration (run the
    same work once outside first). After running what was captured, a check whose key count
    exceeds its capacity means incomplete tile lists: grow the capacity (remember_capacity) and
    capture again.
    """
    prev = getattr(_DEFERRED, "checks", None)
    _DEFERRED.checks = []
    try:
        yield _DEFERRED.checks
    finally:
        _DEFERRED.checks = prev


def _sort_buffers(device, stream, capacity: int, tdev):
    """Key/value buffers of 2 * capacity (the radix sort's double buffer), reused per stream."""
    key = (str(device), stream.cuda_stream if stream is not None else 0)
    buf = _SORT_SCRATCH.get(key)
    if buf is None or buf[0].shape[0] < 2 * capacity:
        n = 2 * round_capacity(capacity)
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
    ex = (device, stream)
    F = wp_float(means.dtype)
    V, N, C = views.num_views, means.shape[0], features.shape[1]
    tdev, tdt = means.device, means.dtype
    num_tiles = V * views.tiles_per_view
    depth_base, depth_bits = views.depth_key()
    end_bit = depth_bits + max(1, num_tiles.bit_length())
    config = views.config
    capacity = _KEY_CAPACITY.get(config)
    checks = getattr(_DEFERRED, "checks", None)
    deferred = checks is not None and V * N > 0
    if deferred and (capacity is None or exact):
        raise RuntimeError(f"deferred binning of camera setup {config} needs a remembered key capacity: "
                           "run the same render once outside deferred_key_checks() first")
    padded = capacity is not None and not exact and V * N > 0
    counts = torch.empty(V * N, dtype=torch.int32, device=tdev)
    ranges = torch.empty((num_tiles, 2), dtype=torch.int32, device=tdev)  # zeroed by the count kernel
    if padded:
        keys, values, keys_wp, values_wp = _sort_buffers(device, stream, capacity, tdev)
    surf = surfel_args(means, quats, scales, opacities)
    fill = capacity if padded else 0
    count_tiles(F, surf, views, counts, ranges, keys if padded else _empty(tdev, torch.int64), fill,
                (1 << end_bit) - 1, ex)
    offsets = torch.cumsum(counts, 0, dtype=torch.int32)
    pending = None
    if deferred:
        num_keys = None
        checks.append(KeyCheck(offsets, capacity, config))
    elif padded:
        pending, num_keys = _read_count_async(offsets, device, stream), None
    else:  # one host sync: sizes the buffers exactly
        num_keys = int(offsets[-1].item()) if V * N > 0 else 0
        capacity = num_keys
        _KEY_CAPACITY[config] = round_capacity(num_keys)
    stride = REC + -(-C // 4)
    rows = max(capacity, 1)
    rec = torch.empty((rows * stride, 4), dtype=tdt, device=tdev)
    rec_slot = torch.empty(rows, dtype=torch.int32, device=tdev)
    gw = grad_width(C)
    grad_slot = torch.empty((rows, gw), dtype=tdt, device=tdev) if need_grad else None
    binning = Binning(counts, offsets, ranges, rec, stride, rec_slot, grad_slot, capacity, num_keys, deferred=deferred,
                      _config=config, _pending=pending)
    if capacity == 0:
        return binning
    if not padded:  # exact: the sort covers real keys only, no padding needed
        keys, values, keys_wp, values_wp = _sort_buffers(device, stream, capacity, tdev)
    slot_rec = torch.empty((rows * REC, 4), dtype=tdt, device=tdev)
    slot_id = torch.empty(rows, dtype=torch.int32, device=tdev)
    emit_keys(F, surf, views, N, depth_base, depth_bits, capacity, counts, offsets, keys, values, slot_rec, slot_id, ex)
    with wp.ScopedStream(stream, sync_enter=False):  # the sort runs on warp's current stream
        wp.utils.radix_sort_pairs(keys_wp, values_wp, capacity, 0, end_bit)
    gs = grad_slot if grad_slot is not None else _empty(tdev, tdt)
    _gather_kernel(F)(capacity, [
        binning.args(), desc(keys), desc(values), capacity, depth_bits, num_tiles, desc(slot_rec, 4), desc(slot_id),
        desc(features), C, desc(gs, 4), gw], device, stream)
    return binning
