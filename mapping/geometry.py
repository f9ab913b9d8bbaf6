"""Geometry of vector map elements: resampling, permutations, cropping, mask splitting.

Conventions:
- An element is an (N, 2) array of ego-frame (x, y) points in metres. A polyline is
  open; a polygon is a closed ring stored with first == last (``closed=True``).
  Functions that take a ring also accept it without the repeated point.
- Resampling is by arc length: N points at equal distances along the element, the
  first and last input points kept exactly (so a closed ring stays closed).
- BEV masks are (H, W) bool rasters in the orientation of ``mapping.conventions``
  (row 0 at x = x_max, column 0 at y = y_max, pixel centres at index + 0.5);
  True means observed. Points outside the grid are unobserved.
- Mask splitting (paper Sec. 3.3): an element is cut into maximal runs of vertices
  whose points and connecting edges lie in observed cells only. An edge's cells are
  found exactly, by its crossings of the grid lines (not by sampling). Runs shorter
  than ``min_points`` vertices are dropped, the others resampled to ``num_points``.
  An uncut polygon stays a closed polygon; a cut one becomes open polylines (the run
  starts after a masked edge and may wrap past the ring's first vertex).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import shapely
import torch
import torch.nn.functional as F

from mapping.conventions import BEV, MIN_SUBSEGMENT_POINTS, NUM_POINTS, POLYGON_CLASSES, BevGrid
from mapping.data.records import MapElement, VectorMap

_CLOSE_ATOL = 1e-6  # metres: first and last point closer than this make a ring "stored closed"
_EDGE_EPS = 1e-9  # pixels: keeps clamped coordinates inside the last row/column


def _as_points(name: str, points, min_len: int = 2) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < min_len:
        raise ValueError(f"{name} must be an (N>={min_len}, 2) array of points, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{name} contains non-finite coordinates")
    return pts


def _check_num_points(num_points: int) -> None:
    if not isinstance(num_points, (int, np.integer)) or num_points < 2:
        raise ValueError(f"num_points must be an int >= 2, got {num_points!r}")


def is_stored_closed(points: np.ndarray) -> bool:
    """Whether a ring repeats its first point at the end."""
    return len(points) > 1 and bool(np.all(np.abs(points[0] - points[-1]) <= _CLOSE_ATOL))


# ----------------------------------------------------------------------------- resampling


def resample_polyline(points, num_points: int, closed: bool = False) -> np.ndarray:
    """(N, 2) -> (num_points, 2) at equal arc-length steps, like shapely's interpolate.

    closed=True closes the ring first (appends the first point if it is not repeated),
    so the result is a closed ring with first == last. A zero-length element returns
    its first point repeated.
    """
    pts = _as_points("points", points)
    _check_num_points(num_points)
    if closed and not is_stored_closed(pts):
        pts = np.vstack([pts, pts[:1]])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= 0.0:
        return np.repeat(pts[:1], num_points, axis=0)
    t = np.linspace(0.0, cum[-1], num_points)
    # side="right" skips zero-length segments: t on a repeated vertex takes the next real one.
    idx = np.clip(np.searchsorted(cum, t, side="right") - 1, 0, len(pts) - 2)
    seg_len = seg[idx]
    frac = np.where(seg_len > 0, (t - cum[idx]) / np.where(seg_len > 0, seg_len, 1.0), 0.0)
    out = pts[idx] + frac[:, None] * (pts[idx + 1] - pts[idx])
    out[0], out[-1] = pts[0], (pts[0] if closed else pts[-1])
    return out


def _safe_norm(v: torch.Tensor) -> torch.Tensor:
    # sqrt has an infinite derivative at 0; zero-length segments get length 0 and gradient 0.
    sq = (v * v).sum(-1)
    pos = sq > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def resample_polylines_torch(
    points: torch.Tensor, num_points: int, counts: torch.Tensor | None = None
) -> torch.Tensor:
    """Batched arc-length resampling: (M, P, 2) -> (M, num_points, 2), differentiable in points.

    counts (M,) gives the number of valid leading points per row (>= 1; the rest is
    padding and ignored); None means all P. Rows are open polylines: to resample a ring,
    pass it with its first point repeated at the end.
    """
    if not isinstance(points, torch.Tensor) or points.ndim != 3 or points.shape[-1] != 2:
        raise ValueError(f"points must be an (M, P, 2) tensor, got {getattr(points, 'shape', type(points))}")
    _check_num_points(num_points)
    m, p, _ = points.shape
    dev = points.device
    if counts is None:
        counts = torch.full((m,), p, dtype=torch.long, device=dev)
    counts = counts.to(device=dev, dtype=torch.long)
    if counts.shape != (m,) or (m and (counts.min() < 1 or counts.max() > p)):
        raise ValueError(f"counts must be (M,) = ({m},) with values in [1, {p}], got {counts.tolist()}")
    if m == 0:
        return points.new_zeros((0, num_points, 2))
    return _resample_runs(points, num_points, counts)


def _resample_runs(points: torch.Tensor, num_points: int, counts: torch.Tensor) -> torch.Tensor:
    """resample_polylines_torch without the validation (which synchronises with the device)."""
    m, p, _ = points.shape
    dev = points.device
    if p == 1:
        return points.expand(m, num_points, 2).clone()
    seg = _safe_norm(points[:, 1:] - points[:, :-1])
    seg = seg * (torch.arange(p - 1, device=dev) < (counts - 1)[:, None])
    cum = torch.cat([seg.new_zeros((m, 1)), torch.cumsum(seg, dim=1)], dim=1)  # (M, P)
    total = cum[:, -1:]
    t = torch.linspace(0.0, 1.0, num_points, device=dev, dtype=points.dtype)[None] * total  # (M, L)
    idx = torch.searchsorted(cum.detach().contiguous(), t.detach().contiguous(), right=True) - 1
    idx = torch.minimum(idx.clamp(min=0), (counts - 2).clamp(min=0)[:, None])
    c0 = torch.gather(cum, 1, idx)
    sl = torch.gather(seg, 1, idx)
    pos = sl > 0
    frac = torch.where(pos, (t - c0) / torch.where(pos, sl, torch.ones_like(sl)), torch.zeros_like(sl))
    p0 = torch.gather(points, 1, idx[..., None].expand(-1, -1, 2))
    p1 = torch.gather(points, 1, (idx + 1).clamp(max=p - 1)[..., None].expand(-1, -1, 2))
    mid = p0 + frac[..., None] * (p1 - p0)
    last = points[torch.arange(m, device=dev), counts - 1][:, None]
    return torch.cat([points[:, :1], mid[:, 1:-1], last], dim=1)


# ----------------------------------------------------------------------------- permutations


def permutations(points, closed: bool) -> np.ndarray:
    """The equivalent point orders of one element: (P, N, 2).

    Polyline: itself and reversed (P = 2). Polygon: every start vertex in both
    directions (P = 2 n for a ring of n distinct vertices); a ring stored closed
    (first == last) yields closed rings of N points, one stored open yields open ones.
    The first permutation is the element itself.
    """
    pts = _as_points("points", points)
    if not closed:
        return np.stack([pts, pts[::-1]])
    stored_closed = is_stored_closed(pts)
    ring = pts[:-1] if stored_closed else pts
    n = len(ring)
    k = np.arange(n)
    j = np.arange(len(pts))
    fwd = (k[:, None] + j[None]) % n  # j = n wraps to the start: the closing point
    bwd = (k[:, None] - j[None]) % n
    return ring[np.concatenate([fwd, bwd])]


def permutations_torch(points: torch.Tensor, closed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched permutations: (M, L, 2), closed (M,) -> (M, 2(L-1), L, 2) and a valid mask (M, 2(L-1)).

    Closed rows must be stored closed (first == last; checked on the CPU), as resampled labels are: they get
    all 2(L-1) shifts x directions; open rows get [itself, reversed] and padding copies
    of themselves marked invalid. Permutation 0 is the element itself.
    """
    if points.ndim != 3 or points.shape[-1] != 2 or points.shape[1] < 2:
        raise ValueError(f"points must be an (M, L>=2, 2) tensor, got {tuple(points.shape)}")
    m, length, _ = points.shape
    closed = torch.as_tensor(closed, dtype=torch.bool, device=points.device)
    if closed.shape != (m,):
        raise ValueError(f"closed must have shape ({m},), got {tuple(closed.shape)}")
    gap = (points[:, 0] - points[:, -1]).abs().amax(-1)
    # checked on the CPU only: on a GPU reading the answer would stall the training step (labels are closed
    # by construction there, mapping.train.targets)
    if points.device.type == "cpu" and bool((closed & (gap > _CLOSE_ATOL)).any()):
        raise ValueError("closed rows of points must repeat their first point at the end (first == last)")
    n = length - 1
    dev = points.device
    k = torch.arange(n, device=dev)
    j = torch.arange(length, device=dev)
    ring_idx = torch.cat([(k[:, None] + j) % n, (k[:, None] - j) % n])  # (2n, L)
    line_idx = torch.cat([j[None], j.flip(0)[None], j[None].expand(2 * n - 2, -1)])  # (2n, L)
    idx = torch.where(closed[:, None, None], ring_idx[None], line_idx[None])  # (M, 2n, L)
    perms = torch.gather(points[:, None].expand(-1, 2 * n, -1, -1), 2, idx[..., None].expand(-1, -1, -1, 2))
    valid = closed[:, None] | (torch.arange(2 * n, device=dev) < 2)[None]
    return perms, valid


@functools.cache
def polygon_class_ids(device: torch.device) -> torch.Tensor:
    """The POLYGON_CLASSES ids as a tensor on `device`, made once (a new one per call would be a host-to-device
    copy, which waits for the device)."""
    return torch.tensor(sorted(POLYGON_CLASSES), device=device)


# ----------------------------------------------------------------------------- cropping


def _box(grid: BevGrid):
    return shapely.box(grid.x_range[0], grid.y_range[0], grid.x_range[1], grid.y_range[1])


def clip_polyline(points, grid: BevGrid = BEV) -> list[np.ndarray]:
    """Parts of a polyline inside the closed BEV range, in order along the line.

    Segment-wise Liang-Barsky clipping: vertices inside are kept as they are and the
    cuts lie exactly on the range border. (shapely's overlay would node the line at its
    self-crossings and may rotate closed lines, which changes the element.)
    """
    pts = _as_points("points", points)
    p0, d = pts[:-1], np.diff(pts, axis=0)
    t0, t1 = np.zeros(len(d)), np.ones(len(d))
    lo = np.array([grid.x_range[0], grid.y_range[0]])
    hi = np.array([grid.x_range[1], grid.y_range[1]])
    for axis in range(2):
        for p, q in ((-d[:, axis], p0[:, axis] - lo[axis]), (d[:, axis], hi[axis] - p0[:, axis])):
            with np.errstate(divide="ignore", invalid="ignore"):
                r = q / p
            t0 = np.where(p < 0, np.maximum(t0, r), t0)
            t1 = np.where(p > 0, np.minimum(t1, r), t1)
            t0 = np.where((p == 0) & (q < 0), np.inf, t0)  # parallel to this border and outside
    keep = t0 <= t1
    parts: list[list[np.ndarray]] = []
    for i in np.flatnonzero(keep):
        # clipping only removes rounding: cut points land exactly on the border
        a, b = np.clip(p0[i] + t0[i] * d[i], lo, hi), np.clip(p0[i] + t1[i] * d[i], lo, hi)
        if parts and i > 0 and keep[i - 1] and t1[i - 1] == 1.0 and t0[i] == 0.0:
            parts[-1].append(b)  # the shared vertex is inside: same part
        else:
            parts.append([a, b])
    out = [np.asarray(part) for part in parts]
    return [part for part in out if np.ptp(part, axis=0).max() > 0]  # drop parts that only touch the border


def clip_polygon(points, grid: BevGrid = BEV) -> list[np.ndarray]:
    """Parts of a polygon inside the BEV range as closed counter-clockwise rings (first == last)."""
    pts = _as_points("points", points, min_len=3)
    poly = shapely.Polygon(pts)
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
    clipped = poly.intersection(_box(grid))
    rings = []
    for part in shapely.get_parts(clipped):
        if isinstance(part, shapely.Polygon) and part.area > 0:
            rings.append(np.asarray(shapely.geometry.polygon.orient(part, 1.0).exterior.coords, dtype=np.float64))
    return rings


def crop_vector_map(vmap: VectorMap, grid: BevGrid = BEV) -> VectorMap:
    """Every element clipped to the BEV range; polygon classes stay closed rings."""
    out = []
    for e in vmap.elements:
        if int(e.cls) in POLYGON_CLASSES and len(e.points) >= 3:
            parts = clip_polygon(e.points, grid)
        else:
            parts = clip_polyline(e.points, grid)
        out.extend(MapElement(e.cls, part) for part in parts)
    return VectorMap(tuple(out))


# ----------------------------------------------------------------------------- BEV masks


@dataclass(frozen=True)
class BevMask:
    """An observed-area raster over a BEV grid."""

    mask: np.ndarray  # (H, W) bool, True = observed; mapping.conventions orientation
    grid: BevGrid

    def __post_init__(self) -> None:
        if not isinstance(self.mask, np.ndarray) or self.mask.dtype != bool or self.mask.shape != self.grid.shape:
            got = (getattr(self.mask, "dtype", type(self.mask)), getattr(self.mask, "shape", None))
            raise ValueError(f"BevMask.mask must be a bool array of shape {self.grid.shape}, got {got}")

    @property
    def coverage(self) -> float:
        return float(self.mask.mean())


def grid_for_mask(shape: tuple[int, int], bev: BevGrid = BEV) -> BevGrid:
    """The grid over bev's range whose raster has this (H, W) shape (square pixels)."""
    h, w = int(shape[0]), int(shape[1])
    if h <= 0 or w <= 0:
        raise ValueError(f"mask shape must be positive (H, W), got {shape}")
    res_x = (bev.x_range[1] - bev.x_range[0]) / h
    res_y = (bev.y_range[1] - bev.y_range[0]) / w
    if abs(res_x - res_y) > 1e-9 * res_x:
        raise ValueError(
            f"mask shape {shape} gives non-square pixels over the range {bev.x_range} x {bev.y_range}: "
            f"{res_x} m along x vs {res_y} m along y"
        )
    return bev.with_resolution(res_x)


def _check_mask(mask, grid: BevGrid | None, stacked: bool = False) -> BevGrid:
    if mask.ndim != 2 + stacked:
        want = "a (K, H, W) stack of rasters" if stacked else "an (H, W) raster"
        raise ValueError(f"mask must be {want}, got shape {tuple(mask.shape)}")
    shape = tuple(mask.shape[-2:])
    grid = grid_for_mask(shape) if grid is None else grid
    if shape != grid.shape:
        raise ValueError(f"mask shape {shape} does not match the grid's {grid.shape}")
    return grid


# ----------------------------------------------------------------------------- mask splitting: reference


@dataclass(frozen=True)
class Subsegment:
    """One observed run of an element."""

    points: np.ndarray  # (num_points, 2) metres
    closed: bool  # True: an uncut (or re-closed) polygon, first == last


def _segment_observed(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> bool:
    """Amanatides-Woo walk through every cell the segment a -> b (pixel coords) crosses."""
    r, c = int(np.floor(a[0])), int(np.floor(a[1]))
    r_end, c_end = int(np.floor(b[0])), int(np.floor(b[1]))
    d = b - a
    step = [1 if d[i] > 0 else -1 for i in range(2)]
    t_max, t_delta = [np.inf, np.inf], [np.inf, np.inf]
    for i, cell in enumerate((r, c)):
        if d[i] != 0:
            t_max[i] = ((cell + (d[i] > 0)) - a[i]) / d[i]
            t_delta[i] = abs(1.0 / d[i])
    while True:
        if not mask[r, c]:
            return False
        if (r, c) == (r_end, c_end):
            return True
        axis = 0 if t_max[0] < t_max[1] else 1
        if t_max[axis] > 1.0:
            return True
        if axis == 0:
            r += step[0]
        else:
            c += step[1]
        t_max[axis] += t_delta[axis]


def _pixel_coords(points: np.ndarray, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (row, col) clamped into the raster, and whether each point lies in the closed range."""
    rc = grid.xy_to_pixel(points)
    h, w = grid.shape
    tol = 1e-6
    inside = (rc[:, 0] >= -tol) & (rc[:, 0] <= h + tol) & (rc[:, 1] >= -tol) & (rc[:, 1] <= w + tol)
    clamped = np.stack([np.clip(rc[:, 0], 0.0, h - _EDGE_EPS), np.clip(rc[:, 1], 0.0, w - _EDGE_EPS)], axis=1)
    return clamped, inside


def split_element_by_mask(
    points,
    closed: bool,
    mask: np.ndarray,
    grid: BevGrid | None = None,
    *,
    min_points: int = MIN_SUBSEGMENT_POINTS,
    num_points: int = NUM_POINTS,
    reclose_cut_polygons: bool = False,
) -> list[Subsegment]:
    """Split one element by a BEV mask (numpy, one element; see split_by_mask for batches).

    Returns the observed runs of at least min_points vertices, each resampled to
    num_points, in order along the element. reclose_cut_polygons=True closes each run
    of a cut polygon again (the reference's GT masking for evaluation).
    """
    pts = _as_points("points", points)
    mask = np.asarray(mask)
    grid = _check_mask(mask, grid)
    if min_points < 2:
        raise ValueError(f"min_points must be >= 2, got {min_points}")
    rc, inside = _pixel_coords(pts, grid)
    cells = rc.astype(np.int64)
    vert_ok = inside & mask[cells[:, 0], cells[:, 1]].astype(bool)
    if closed:
        n = len(pts) - 1 if is_stored_closed(pts) else len(pts)
        ends = [(i, (i + 1) % n) for i in range(n)]
    else:
        n = len(pts)
        ends = [(i, i + 1) for i in range(n - 1)]
    edge_ok = np.array([vert_ok[a] and vert_ok[b] and _segment_observed(rc[a], rc[b], mask) for a, b in ends])
    if closed and edge_ok.all():
        ring = np.vstack([pts[:n], pts[:1]])
        return [Subsegment(resample_polyline(ring, num_points, closed=True), True)] if n + 1 >= min_points else []
    if closed:
        start = (int(np.flatnonzero(~edge_ok)[0]) + 1) % n
        order = [(start + j) % n for j in range(n + 1)]
        seq_ok = [edge_ok[(start + j) % n] for j in range(n)]
    else:
        order, seq_ok = list(range(n)), list(edge_ok)
    out, j = [], 0
    while j < len(seq_ok):
        if not seq_ok[j]:
            j += 1
            continue
        k = j
        while k < len(seq_ok) and seq_ok[k]:
            k += 1
        run = pts[order[j : k + 1]]  # k - j valid edges -> k - j + 1 vertices
        if len(run) >= min_points:
            reclose = closed and reclose_cut_polygons
            out.append(Subsegment(resample_polyline(run, num_points, closed=reclose), reclose))
        j = k
    return out


# ----------------------------------------------------------------------------- mask splitting: batched


@dataclass(frozen=True)
class MaskSplit:
    """Observed runs of a batch of M elements (tensors on the input's device)."""

    points: torch.Tensor  # (S, num_points, 2) resampled runs, metres, input dtype
    source: torch.Tensor  # (S,) long, index of the element each run comes from (non-decreasing)
    closed: torch.Tensor  # (S,) bool, True for an uncut (or re-closed) polygon, first == last
    num_pieces: torch.Tensor  # (M,) long, kept runs per element; 0 = fully masked (or only short runs)
    uncut: torch.Tensor  # (M,) bool, no vertex or edge of the element touches a masked cell


def _edges_observed(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """(..., 2) pixel-coordinate segment ends -> (...) whether every cell the segment crosses is observed.

    mask (K, H, W); offset (...) the flat start (k H W) of each segment's raster.
    Exact, without sampling: the segment enters a new cell only where it crosses a row
    or column line, and the cells on both sides of each crossing point are the ones it
    passes through (the end cells are the vertices' own, checked by the caller).
    """
    h, w = mask.shape[-2:]
    flat = mask.reshape(-1)
    ok = torch.ones(a.shape[:-1], dtype=torch.bool, device=a.device)
    d = b - a
    fa, fb = torch.floor(a), torch.floor(b)
    n_cross = (fb - fa).abs().long()  # (..., 2) grid lines crossed along each axis
    for axis, size in ((0, h), (1, w)):
        count = int(n_cross[..., axis].max()) if n_cross.numel() else 0
        if count == 0:
            continue
        other = 1 - axis
        line = torch.minimum(fa[..., axis], fb[..., axis])[..., None] + 1 + torch.arange(count, device=a.device)
        da = d[..., axis : axis + 1]
        t = (line - a[..., axis : axis + 1]) / torch.where(da == 0, torch.ones_like(da), da)
        cross = (a[..., other : other + 1] + t * d[..., other : other + 1]).floor().long()
        cross = cross.clamp(0, (w if axis == 0 else h) - 1)
        line = line.long().clamp(1, size - 1)  # crossings lie strictly inside the raster
        # flat indices of the cells before and after each crossing: one gather for both
        lin = line * w + cross if axis == 0 else cross * w + line
        lin = torch.stack([lin - (w if axis == 0 else 1), lin], dim=-1) + offset[..., None, None]
        seen = torch.take(flat, lin).all(dim=-1)
        valid = torch.arange(count, device=a.device) < n_cross[..., axis : axis + 1]
        ok &= (seen | ~valid).all(dim=-1)
    return ok


def split_by_mask(
    points: torch.Tensor,
    closed: torch.Tensor,
    mask: torch.Tensor,
    grid: BevGrid | None = None,
    *,
    min_points: int = MIN_SUBSEGMENT_POINTS,
    num_points: int = NUM_POINTS,
    reclose_cut_polygons: bool = False,
    normalized: bool = False,
    mask_index: torch.Tensor | None = None,
) -> MaskSplit:
    """Split a batch of elements by a BEV mask, vectorised; same result as split_element_by_mask per row.

    points (M, N, 2) ego xy in metres, or with normalized=True the model's (u, v) in
    [0, 1]^2 over the grid's range (mapping.conventions.normalize_points), in which case
    the runs come back normalised too. A tensor, or an array converted to float64 on the CPU;
    closed (M,) bool marks polygons (stored closed or not); mask (H, W) bool, True =
    observed, on the same device, or a stack (K, H, W) of masks with mask_index (M,) naming
    each element's (e.g. one per sample, for every decoder layer's predictions at once);
    grid defaults to the BEV range at the mask's resolution. Runs on the points' device;
    the number of runs (and of grid lines an edge crosses) is data dependent, so a call
    synchronises with the device a few times (the same few for any batch size).
    """
    if not isinstance(points, torch.Tensor):
        points = torch.as_tensor(np.asarray(points, dtype=np.float64))
    if points.ndim != 3 or points.shape[-1] != 2 or points.shape[1] < 2:
        raise ValueError(f"points must be an (M, N>=2, 2) tensor, got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise TypeError(f"points must be floating point, got {points.dtype}")
    dev = points.device
    mask = torch.as_tensor(mask, device=dev)
    if mask.dtype != torch.bool:
        raise TypeError(f"mask must be bool (True = observed), got {mask.dtype}")
    grid = _check_mask(mask, grid, stacked=mask_index is not None)
    closed = torch.as_tensor(closed, dtype=torch.bool, device=dev)
    m, n, _ = points.shape
    if closed.shape != (m,):
        raise ValueError(f"closed must have shape ({m},), got {tuple(closed.shape)}")
    if mask_index is None:  # one mask for all: a stack of one
        mask, mask_index = mask[None], torch.zeros(m, dtype=torch.long, device=dev)
    else:
        mask_index = torch.as_tensor(mask_index, device=dev)
        if mask_index.shape != (m,) or mask_index.dtype not in (torch.int32, torch.int64):
            raise ValueError(f"mask_index must be ({m},) integers, got {tuple(mask_index.shape)} {mask_index.dtype}")
        lo_hi = torch.aminmax(mask_index) if m else None
        if lo_hi is not None and (int(lo_hi.min) < 0 or int(lo_hi.max) >= mask.shape[0]):
            raise ValueError(f"mask_index must lie in 0..{mask.shape[0] - 1}, got {lo_hi.min}..{lo_hi.max}")
        mask_index = mask_index.long()
    if min_points < 2:
        raise ValueError(f"min_points must be >= 2, got {min_points}")
    _check_num_points(num_points)
    h, w = grid.shape
    if normalized:
        lo = points.new_tensor([grid.x_range[0], grid.y_range[0]])
        extent = points.new_tensor([grid.x_range[1] - grid.x_range[0], grid.y_range[1] - grid.y_range[0]])
        kw = dict(min_points=min_points, num_points=num_points, reclose_cut_polygons=reclose_cut_polygons)
        res = split_by_mask(points * extent + lo, closed, mask, grid, mask_index=mask_index, **kw)
        return MaskSplit((res.points - lo) / extent, res.source, res.closed, res.num_pieces, res.uncut)

    # pixel coordinates in float64 (the cut is discrete; only the final resampling is differentiable);
    # points outside the closed range are unobserved
    xy = points.detach().double()
    row = (grid.x_range[1] - xy[..., 0]) / grid.resolution
    col = (grid.y_range[1] - xy[..., 1]) / grid.resolution
    tol = 1e-6
    inside = (row >= -tol) & (row <= h + tol) & (col >= -tol) & (col <= w + tol)
    rc = torch.stack([row.clamp(0.0, h - _EDGE_EPS), col.clamp(0.0, w - _EDGE_EPS)], dim=-1)
    offset = (mask_index * (h * w))[:, None]  # (M, 1) start of each element's raster in the flat stack
    cells = rc[..., 0].long().clamp(max=h - 1) * w + rc[..., 1].long().clamp(max=w - 1) + offset
    vert_ok = inside & torch.take(mask, cells)

    # edges j -> j+1 (polylines: j < N-1); rings wrap at n_ring (N-1 when stored closed)
    stored = closed & ((points[:, 0] - points[:, -1]).abs().amax(-1) <= _CLOSE_ATOL)
    n_ring = torch.where(stored, n - 1, n)[:, None]  # (M, 1)
    j = torch.arange(n, device=dev)[None]
    exists = torch.where(closed[:, None], j < n_ring, j < n - 1)
    end = torch.where(closed[:, None], (j + 1) % n_ring, (j + 1).clamp(max=n - 1))
    rc_end = torch.gather(rc, 1, end[..., None].expand(-1, -1, 2))
    edge_ok = exists & vert_ok & torch.gather(vert_ok, 1, end) & _edges_observed(rc, rc_end, mask, offset)
    uncut = (edge_ok | ~exists).all(dim=1)

    # unroll each cut ring to start after its first masked edge; an uncut ring starts at 0
    first_bad = (exists & ~edge_ok).int().argmax(dim=1)
    start = torch.where((closed & ~uncut)[:, None], (first_bad[:, None] + 1) % n_ring, torch.zeros_like(n_ring))
    k = torch.arange(n + 1, device=dev)[None]
    order = torch.where(closed[:, None], (start + k) % n_ring, k.clamp(max=n - 1))  # (M, N+1) vertex ids
    seq_edge = torch.where(closed[:, None], (start + k[:, :n]) % n_ring, k[:, :n])
    seq_ok = torch.gather(edge_ok, 1, seq_edge) & torch.where(closed[:, None], k[:, :n] < n_ring, k[:, :n] < n - 1)

    # runs of valid edges: [a, b) edges -> vertices order[a..b]
    step = torch.diff(F.pad(seq_ok.to(torch.int8), (1, 1)), dim=1)
    starts, stops = (step == 1).nonzero(), (step == -1).nonzero()  # row-major: paired per row
    count = stops[:, 1] - starts[:, 1] + 1
    keep = count >= min_points
    src, a, count = starts[keep, 0], starts[keep, 1], count[keep]
    s = len(src)
    pos = torch.minimum(a[:, None] + torch.arange(n + 2, device=dev)[None], (a + count - 1)[:, None]).clamp(max=n)
    vid = torch.gather(order[src], 1, pos)  # (S, N+2): positions past the run repeat its last vertex
    run = torch.gather(points[src], 1, vid[..., None].expand(-1, -1, 2))
    ring_piece = closed[src] & uncut[src]
    reclose = closed[src] & ~uncut[src] if reclose_cut_polygons else torch.zeros_like(ring_piece)
    if reclose_cut_polygons and bool(reclose.any()):
        rows = reclose.nonzero()[:, 0]
        run = run.clone()
        run[rows, count[rows]] = run[rows, 0]
        count = count + reclose.long()
    out = _resample_runs(run, num_points, count) if s else points.new_zeros((0, num_points, 2))
    piece_closed = ring_piece | reclose
    is_last = (torch.arange(num_points, device=dev) == num_points - 1)[None, :, None]
    out = torch.where(piece_closed[:, None, None] & is_last, out[:, :1], out)  # exact closure
    return MaskSplit(
        points=out,
        source=src,
        closed=piece_closed,
        num_pieces=torch.zeros(m, dtype=torch.long, device=dev).index_add_(0, src, torch.ones_like(src)),
        uncut=uncut,
    )
