"""Projection and culling of surfels into views: the two per-(view, surfel) kernels of binning.

Culling (a view does not see a surfel): centre depth outside (near, far), opacity <= 1/255,
or the cut-off disc u^2 + v^2 <= 2 ln(255 opacity) (outside it alpha < 1/255) not entirely
beyond the near plane. The pixel box of the projected disc (exact, from the dual conic)
united with the low-pass disc and padded by 1 px covers every pixel with alpha >= 1/255,
so binning never changes the image, and the rasteriser skips a splat at pixels outside its
box before evaluating it (engine.kernels.surfel_math.splat_pixel_rect).

`count_tiles` writes how many 16 x 16 tiles each (view, surfel) touches (0 if culled);
`emit_keys` computes each visible splat once, at its slot (the first key index of (v, n)
after the scan), stores its record and emits one sort key per touched tile
(engine.kernels.surfel_binning describes the key).
"""

# no `from __future__ import annotations`: warp evaluates kernel annotations against closures

import functools
from dataclasses import dataclass

import warp as wp

from engine.kernels.launch import Launcher, desc, desc2d
from engine.kernels.surfel_math import TILE, splat_funcs


@dataclass(frozen=True)
class _ProjectKernels:
    count: Launcher
    emit: Launcher


@functools.cache
def _project_kernels(F) -> _ProjectKernels:
    fn = splat_funcs(F)
    vec4 = fn.vec4
    splat_camera, splat_pixel_rect, splat_aux, store_splat = fn.splat_camera, fn.splat_pixel_rect, fn.splat_aux, \
        fn.store_splat
    module = f"surfel_project_{F.__name__}"

    @wp.kernel(enable_backward=False, module=module)
    def count_splat_tiles_kernel(
        surf: fn.Surfels, views: fn.Views, num_items: int, counts: wp.array(dtype=wp.int32),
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
        N = surf.means.shape[0]
        v = i // N
        n = i - v * N
        view = views.w2c[v]
        mu = surf.means[n]
        # cheap depth cull first: most surfels of a large field are behind or far away
        mz = view[2, 0] * mu[0] + view[2, 1] * mu[1] + view[2, 2] * mu[2] + view[2, 3]
        if not (mz > views.near and mz < views.far):
            counts[i] = 0
            return
        P = splat_camera(mu, surf.quats[n], surf.scales[n], view)
        r = splat_pixel_rect(P, surf.opacities[n], views.intr[v], views.ortho, views.near, views.far, views.width,
                             views.height)
        if r[2] < r[0]:
            counts[i] = 0
            return
        counts[i] = (r[2] // TILE - r[0] // TILE + 1) * (r[3] // TILE - r[1] // TILE + 1)

    @wp.kernel(enable_backward=False, module=module)
    def emit_splat_keys_kernel(
        surf: fn.Surfels, views: fn.Views, depth_base: int, depth_bits: int, capacity: int,
        counts: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32), keys: wp.array(dtype=wp.int64),
        values: wp.array(dtype=wp.int32), slot_rec: wp.array(dtype=vec4), slot_id: wp.array(dtype=wp.int32),
    ):
        v, n = wp.tid()
        idx = v * surf.means.shape[0] + n
        count = counts[idx]
        if count == 0:
            return
        slot = offsets[idx] - count  # offsets is the inclusive scan
        if slot >= capacity:  # overflow: nothing past the buffers is written, the caller re-bins
            return
        P = splat_camera(surf.means[n], surf.quats[n], surf.scales[n], views.w2c[v])
        o = surf.opacities[n]
        K = views.intr[v]
        r = splat_pixel_rect(P, o, K, views.ortho, views.near, views.far, views.width, views.height)
        store_splat(slot_rec, slot, P, splat_aux(P, o, K, views.ortho), r)
        slot_id[slot] = n
        # near < depth, so the float32 bits of depth are >= those of near (monotone rounding)
        dkey = wp.int64(wp.cast(wp.float32(P[2, 2]), wp.int32) - depth_base)
        k = slot
        for ty in range(r[1] // TILE, r[3] // TILE + 1):
            for tx in range(r[0] // TILE, r[2] // TILE + 1):
                if k < capacity:
                    tile = v * views.tiles_per_view + ty * views.tiles_x + tx
                    keys[k] = (wp.int64(tile) << wp.int64(depth_bits)) | dkey
                    values[k] = slot
                k += 1

    return _ProjectKernels(Launcher(count_splat_tiles_kernel), Launcher(emit_splat_keys_kernel))


def count_tiles(F, surf, views, counts, ranges, keys, fill: int, sentinel: int, ex) -> None:
    """counts[v * N + n] = tiles touched by (v, n); zeroes `ranges`; keys[:fill] = sentinel.

    surf: surfel_api.surfel_args(...); views: ViewBatch; counts (V * N,), ranges (V * tiles, 2)
    int32; keys int64 (at least `fill` long). ex: (warp device, stream).
    """
    num_items = counts.shape[0]
    dim = max(num_items, ranges.shape[0], fill)
    _project_kernels(F).count(dim, [surf, views.args(), num_items, desc(counts), desc2d(ranges), desc(keys), fill,
                                    sentinel], *ex)


def emit_keys(F, surf, views, num_surfels: int, depth_base: int, depth_bits: int, capacity: int, counts, offsets,
              keys, values, slot_rec, slot_id, ex) -> None:
    """Per visible (v, n): its splat record at slot offsets - counts, slot_id[slot] = n, and its tile keys.

    Nothing is written at or past `capacity` (an overflow is re-binned by the caller).
    """
    _project_kernels(F).emit((views.num_views, num_surfels), [
        surf, views.args(), depth_base, depth_bits, capacity, desc(counts), desc(offsets), desc(keys), desc(values),
        desc(slot_rec, 4), desc(slot_id)], *ex)
