"""Lane centreline pseudo-labels from multi-trip ego trajectories (paper Supp. "Centerlines").

Frames and units: trajectories and centreline graphs are in the location's world frame
(the recorded poses, as every pseudo-label stage sees them), metres; a keyframe's label
is in its planar ego frame at the recorded pose (x forward, y left), like the map
pseudo-labels. Every polyline runs in the driving direction. Headings are radians.

Method (CenterlineConfig, lengths in metres):
1. Each trip's ego positions (all frames, keyframes and sweeps) form a polyline,
   resampled every `step` along its arc length (shapely).
2. Lane association: a point of trip a follows trip b where it projects inside b's
   polyline, within `match_distance` of it, with a heading within `match_heading_deg`
   of b's there, so opposite directions and crossing paths never associate. A pair shares
   its lane where each follows the other, decided once on the first trip's points: runs of
   sharing shorter than `min_run` are dropped, then gaps shorter than `min_run` filled, and
   the second trip's points take the decision of their nearest point of the first. A
   shared run ends where the pair's gap first exceeds its median over the run by
   `split_tolerance` (sharing is detected at match_distance, metres after paths part).
3. Each trip is cut wherever its set of partners changes: a divergence (junction
   branch), a merge, or a partner's start or end. A cut's members are the trip and its
   partners; cuts of the same member set that overlap (one projects onto the other)
   form one cluster (union-find over the cuts).
4. A cluster is averaged into one line: every point of its longest cut moves by the mean
   offset to the other cuts (to their nearest point, shapely project / interpolate, where
   it lies inside the cut and within `match_distance`; held constant past a cut's ends,
   which differ a little between trips). Consecutive clusters along a trip
   are the graph's edges and share their end point: the branches of a divergence start
   where the shared line ends, the branches of a merge end where it starts.
5. Per keyframe: the group's graph in the ego frame, clipped to the BEV range, as
   instances: every root-to-leaf path of the clipped graph (`instances=paths`, the
   path-wise centrelines of LaneGAP / MapTRv2, whose GT is built the same way from the
   map's lane graph), or every clipped line (`pieces`); instances shorter than
   `min_length` dropped, the rest resampled to NUM_POINTS. The observed mask is the
   corridor within `observed_radius` of the group's trajectories (what they speak for).

Store (a LabelStore of CENTERLINE_CLASS elements, mapping.labels.store), beside the map
pseudo-label stores and keyed by the same keyframe tokens::

    <data_root>/labels/<world folder>/centerlines_<single|multi>_trip-<hash>/
        groups/<group>.json   one per group, written when its labels are: group, trips, coverage
                              {token: m}, graph {lines (N, 2) world metres, edges, trips per line}
        <token>.npz           per keyframe (mapping.labels.store)
        index.json            written last

<hash> covers CENTERLINE_VERSION, the config and the planned groups.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import shapely
from scipy.cluster.hierarchy import DisjointSet

from mapping.conventions import BEV, CENTERLINE_CLASS, NUM_POINTS, BevGrid, pseudo_label_grid
from mapping.data.io import DataError, atomic_write_json, config_hash, read_json
from mapping.data.provenance import check
from mapping.data.records import MapElement, Trip, VectorMap
from mapping.data.store import WorldStore
from mapping.data.synthetic.gt import planar_pose
from mapping.eval.chamfer_ap import ScoredElement, evaluate_chamfer_ap
from mapping.eval.observed import mask_elements
from mapping.geometry import BevMask, clip_polyline, resample_polyline
from mapping.labels.post import PseudoLabel
from mapping.labels.store import LabelStore, write_index, write_label

CENTERLINE_VERSION = 1
INSTANCES = ("paths", "pieces")
MAX_PATHS = 1000  # root-to-leaf paths per keyframe; more means a graph far denser than a road network
GT_JOIN_TOLERANCE = 0.05  # m: a map lane continues another when it starts this close to the other's end
_MAX_TRIPS = 62  # partner sets are int64 bit sets
_EDGE_EPS = 1e-6  # m: a projection this close to a polyline's end counts as clamped there


@dataclass(frozen=True)
class CenterlineConfig:
    """Hydra group `centerline`: trajectory clustering and per-keyframe labels (metres, degrees).

    Which trips are clustered together is the reconstruction's grouping (recon.multi_trip,
    group_distance, max_trips, splits), so centreline labels cover the map labels' groups.
    """

    step: float = 0.5  # resampling of the trajectories
    match_distance: float = 1.25  # same lane: below half the narrowest lane (3 m), above the trips' misalignment
    match_heading_deg: float = 45.0  # same direction
    min_run: float = 3.0  # shorter runs of following / not following a partner are absorbed
    split_tolerance: float = 0.3  # a shared run ends where two trips part by this much more than their median gap
    min_length: float = 2.0  # shorter instances are dropped
    instances: str = "paths"  # paths (LaneGAP / MapTRv2) | pieces (the graph's edges)
    observed_radius: float = 1.5  # the labels' observed mask: this close to a trajectory of the group
    true_poses: bool = False  # synthetic worlds: the true poses (an oracle of the trips' alignment)

    def __post_init__(self) -> None:
        for name in ("step", "match_distance", "min_run", "split_tolerance", "min_length", "observed_radius"):
            if not getattr(self, name) > 0:
                raise ValueError(f"centerline.{name}: must be > 0 m, got {getattr(self, name)}")
        if not 0 < self.match_heading_deg < 90:
            raise ValueError(f"centerline.match_heading_deg: must be in (0, 90), got {self.match_heading_deg}")
        if self.instances not in INSTANCES:
            raise ValueError(f"centerline.instances: must be one of {INSTANCES}, got {self.instances!r}")


@dataclass(frozen=True)
class CenterlineGraph:
    """Lane centrelines as a directed graph: polylines in the driving direction and their continuations."""

    lines: tuple[np.ndarray, ...]  # (N_i >= 2, 2) metres
    edges: tuple[tuple[int, int], ...]  # (i, j): line j continues line i (i's end is j's start)
    trips: tuple[tuple[int, ...], ...] = ()  # pseudo-labels: per line, the trajectories averaged into it


def graph_from_polylines(lines: Sequence[np.ndarray], tolerance: float = GT_JOIN_TOLERANCE) -> CenterlineGraph:
    """Connect every line to the lines that start where it ends (within tolerance metres), e.g. a map's lanes."""
    lines = tuple(np.asarray(p, dtype=np.float64) for p in lines)
    if not lines:
        return CenterlineGraph((), ())
    starts = np.stack([p[0] for p in lines])
    ends = np.stack([p[-1] for p in lines])
    gap = np.linalg.norm(ends[:, None] - starts[None], axis=-1)
    np.fill_diagonal(gap, np.inf)
    return CenterlineGraph(lines, tuple((int(i), int(j)) for i, j in np.argwhere(gap <= tolerance)))


# ----------------------------------------------------------------------------- clustering


def _runs(values: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of every run of equal values."""
    cuts = np.flatnonzero(values[1:] != values[:-1]) + 1
    bounds = np.concatenate([[0], cuts, [len(values)]])
    return list(zip(bounds[:-1].tolist(), bounds[1:].tolist()))


def _absorb_short_runs(flags: np.ndarray, min_points: int) -> np.ndarray:
    """Runs of True shorter than min_points become False; then runs of False that short become True
    (also at the ends: a trip that starts or stops a step away from its partner's start or end)."""
    out = flags.copy()
    for a, b in _runs(out):
        if out[a] and b - a < min_points:
            out[a:b] = False
    if out.any():
        for a, b in _runs(out):
            if not out[a] and b - a < min_points:
                out[a:b] = True
    return out


@dataclass(frozen=True)
class _Track:
    pts: np.ndarray  # (P, 2) resampled positions
    heading: np.ndarray  # (P,) unwrapped
    line: shapely.LineString
    stations: np.ndarray  # (P,) arc length of every point


def _track(xy: np.ndarray, step: float) -> _Track:
    line = shapely.LineString(xy)
    n = max(int(np.ceil(line.length / step)), 1)
    pts = shapely.get_coordinates(shapely.line_interpolate_point(line, np.linspace(0.0, line.length, n + 1)))
    d = np.gradient(pts, axis=0)
    line = shapely.LineString(pts)
    stations = shapely.line_locate_point(line, shapely.points(pts))
    return _Track(pts, np.unwrap(np.arctan2(d[:, 1], d[:, 0])), line, stations)


def _follows(a: _Track, b: _Track, cfg: CenterlineConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each point of a (P_a,): does it follow b's lane, does it project inside b, and its station on b."""
    pts = shapely.points(a.pts)
    s = shapely.line_locate_point(b.line, pts)
    inside = (s > _EDGE_EPS) & (s < b.line.length - _EDGE_EPS)  # a point past b's ends is not on b's lane
    dh = np.abs(np.angle(np.exp(1j * (a.heading - np.interp(s, b.stations, b.heading)))))
    near = shapely.distance(pts, b.line) <= cfg.match_distance
    return inside & near & (dh <= np.deg2rad(cfg.match_heading_deg)), inside, s


def _trim_runs(flags: np.ndarray, gap: np.ndarray, tolerance: float) -> np.ndarray:
    """Shorten every run of True from both ends while gap exceeds the run's median gap + tolerance.

    Sharing is detected at match_distance, metres after two paths really part; the two
    trips part where their gap first grows beyond its usual value (their misalignment).
    """
    out = flags.copy()
    for i0, i1 in _runs(out):
        if not out[i0]:
            continue
        limit = np.median(gap[i0:i1]) + tolerance
        inside = np.flatnonzero(gap[i0:i1] <= limit)
        out[i0:i1] = False
        if len(inside):
            out[i0 + inside[0] : i0 + inside[-1] + 1] = True
    return out


def _nearest_index(stations: np.ndarray, track: _Track) -> np.ndarray:
    return np.rint(np.interp(stations, track.stations, np.arange(len(track.pts)))).astype(int)


def _shared(a: _Track, b: _Track, cfg: CenterlineConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where trips a and b share a lane, decided once on a's points: (on a (P_a,), on b (P_b,), stations a->b, b->a).

    a's point shares where it follows b and b's point there follows a; short runs are
    absorbed (min_run). b's points take the decision of their nearest point of a where
    they project inside a (short runs absorbed again: b's ends), so both trips are cut at
    the same places.
    """
    min_points = max(int(round(cfg.min_run / cfg.step)), 1)
    follows_ab, _, s_ab = _follows(a, b, cfg)
    follows_ba, inside_ba, s_ba = _follows(b, a, cfg)
    on_a = _absorb_short_runs(follows_ab & follows_ba[_nearest_index(s_ab, b)], min_points)
    on_a = _trim_runs(on_a, shapely.distance(shapely.points(a.pts), b.line), cfg.split_tolerance)
    on_b = _absorb_short_runs(inside_ba & on_a[_nearest_index(s_ba, a)], min_points)
    return on_a, on_b, s_ab, s_ba


def _cut_points(track: _Track, i0: int, i1: int) -> np.ndarray:
    """A cut's points, with the next cut's first point so that consecutive cuts touch."""
    return track.pts[i0 : min(i1 + 1, len(track.pts))]


def _average(cuts: list[np.ndarray], cfg: CenterlineConfig) -> np.ndarray:
    """Mean polyline of a cluster's cuts at the points of its longest one.

    Each other cut contributes its offset to the reference where the reference's point
    projects inside it within match_distance; elsewhere (past its ends, where cuts of
    different trips start or stop a little apart) its nearest such offset is held, so the
    average has no step where a member starts or stops contributing.
    """
    ref = max(cuts, key=len)
    offset = np.zeros_like(ref)
    count = 1
    ref_pts, idx = shapely.points(ref), np.arange(len(ref))
    for other in cuts:
        if other is ref:
            continue
        line = shapely.LineString(other)
        s = shapely.line_locate_point(line, ref_pts)
        d = shapely.get_coordinates(shapely.line_interpolate_point(line, s)) - ref
        ok = (s > _EDGE_EPS) & (s < line.length - _EDGE_EPS) & (np.linalg.norm(d, axis=1) <= cfg.match_distance)
        if ok.any():
            offset += np.stack([np.interp(idx, idx[ok], d[ok, k]) for k in range(2)], axis=1)
            count += 1
    return ref + offset / count


def _tracks(trajectories: Sequence[np.ndarray], cfg: CenterlineConfig) -> list[_Track | None]:
    if len(trajectories) > _MAX_TRIPS:
        n = len(trajectories)
        raise ValueError(f"trajectories: at most {_MAX_TRIPS} per group (partner sets are int64 bits), got {n}")
    out: list[_Track | None] = []
    for i, xy in enumerate(trajectories):
        xy = np.asarray(xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or not np.isfinite(xy).all():
            raise ValueError(f"trajectories[{i}] must be a finite (P, 2) array, got {xy.shape}")
        long_enough = len(xy) >= 2 and shapely.LineString(xy).length >= cfg.min_length
        out.append(_track(xy, cfg.step) if long_enough else None)  # shorter ones label nothing
    return out


def cluster_trajectories(trajectories: Sequence[np.ndarray], cfg: CenterlineConfig) -> CenterlineGraph:
    """The centreline graph of a group of trajectories ((P_i, 2) world xy each, in driving order)."""
    tracks = _tracks(trajectories, cfg)
    live = [i for i, t in enumerate(tracks) if t is not None]
    stations: dict[tuple[int, int], np.ndarray] = {}  # (a, b) -> (P_a,) stations of a's points on b
    partners = {a: np.zeros(len(tracks[a].pts), np.int64) for a in live}  # (P,) bit sets of lane partners
    for n, a in enumerate(live):
        for b in live[n + 1 :]:
            on_a, on_b, stations[a, b], stations[b, a] = _shared(tracks[a], tracks[b], cfg)
            partners[a] |= on_a.astype(np.int64) << b
            partners[b] |= on_b.astype(np.int64) << a
    # cuts: (trip, start, stop, member bit set); cuts of one member set that overlap are one cluster
    cuts = [(a, i0, i1, int(partners[a][i0]) | (1 << a)) for a in live for i0, i1 in _runs(partners[a])]
    by_trip: dict[int, list[int]] = {}
    for k, cut in enumerate(cuts):
        by_trip.setdefault(cut[0], []).append(k)
    clusters = DisjointSet(range(len(cuts)))
    for k, (a, i0, i1, members) in enumerate(cuts):
        for b in live:
            if b == a or not members >> b & 1:
                continue
            s, st = stations[a, b][i0:i1], tracks[b].stations
            for m in by_trip[b]:
                _, j0, j1, other = cuts[m]
                if other == members and s.min() <= st[j1 - 1] and s.max() >= st[j0]:
                    clusters.merge(k, m)
    subsets = sorted((sorted(c) for c in clusters.subsets()), key=lambda c: c[0])
    index = {k: n for n, ks in enumerate(subsets) for k in ks}
    lines = [_average([_cut_points(tracks[cuts[k][0]], cuts[k][1], cuts[k][2]) for k in ks], cfg) for ks in subsets]
    members = [cuts[ks[0]][3] for ks in subsets]
    keep = [len(p) >= 2 and np.ptp(p, axis=0).max() > 0 for p in lines]
    sequences = [[index[k] for k in by_trip[a] if keep[index[k]]] for a in live]
    edges = sorted({(p, q) for seq in sequences for p, q in zip(seq[:-1], seq[1:])})
    _join_consecutive(lines, members, edges)
    new_id = np.cumsum(keep) - 1
    return CenterlineGraph(
        tuple(p for p, k in zip(lines, keep) if k),
        tuple((int(new_id[p]), int(new_id[q])) for p, q in edges),
        tuple(tuple(i for i in live if m >> i & 1) for m, k in zip(members, keep) if k),
    )


def _join_consecutive(lines: list[np.ndarray], members: list[int], edges: Iterable[tuple[int, int]]) -> None:
    """Make the two lines of every edge share their end point (in place).

    A line shared by more trips than its successor is where a divergence starts: the
    successor starts at its end. Otherwise (a merge, or a change of partners) the line
    ends where its successor starts. Ends are read before any is moved.
    """
    starts = [p[0].copy() for p in lines]
    ends = [p[-1].copy() for p in lines]
    for p, q in edges:
        if bin(members[p]).count("1") > bin(members[q]).count("1"):
            lines[q][0] = ends[p]
        else:
            lines[p][-1] = starts[q]


# ----------------------------------------------------------------------------- per-keyframe labels


def _bev_parts(graph: CenterlineGraph, ego_to_world: np.ndarray, grid: BevGrid):
    """Every line clipped to grid in the planar ego frame, and the edges between parts that still touch."""
    ego_from_world = np.linalg.inv(planar_pose(ego_to_world))
    parts: list[np.ndarray] = []
    first: dict[int, int] = {}  # line -> its part that starts where the line starts (inside the range)
    last: dict[int, int] = {}
    for i, line in enumerate(graph.lines):
        local = line @ ego_from_world[:2, :2].T + ego_from_world[:2, 2]
        clipped = clip_polyline(local, grid)
        if not clipped:
            continue
        # the line's own end inside the range (clipping recomputes it as p0 + 1 (p1 - p0): a rounding off)
        if np.abs(clipped[0][0] - local[0]).max() <= _EDGE_EPS:
            first[i] = len(parts)
        if np.abs(clipped[-1][-1] - local[-1]).max() <= _EDGE_EPS:
            last[i] = len(parts) + len(clipped) - 1
        parts.extend(clipped)
    return parts, [(last[i], first[j]) for i, j in graph.edges if i in last and j in first]


def _paths(n: int, edges: Sequence[tuple[int, int]]) -> list[list[int]]:
    """Every simple path from a node without predecessors to one without successors (LaneGAP / MapTRv2).

    Nodes no such path reaches (on a cycle without an entry) become paths of their own.
    """
    succ: list[list[int]] = [[] for _ in range(n)]
    has_pred = np.zeros(n, bool)
    for i, j in edges:
        succ[i].append(j)
        has_pred[j] = True
    out: list[list[int]] = []
    stack = [[r] for r in reversed(range(n)) if not has_pred[r]]
    while stack:
        path = stack.pop()
        nxt = [j for j in succ[path[-1]] if j not in path]
        if not nxt:
            out.append(path)
            if len(out) > MAX_PATHS:
                raise ValueError(f"a centreline graph of {n} parts has more than {MAX_PATHS} root-to-leaf paths")
        stack.extend(path + [j] for j in reversed(nxt))
    seen = {i for p in out for i in p}
    return out + [[i] for i in range(n) if i not in seen]


def bev_instances(
    graph: CenterlineGraph, ego_to_world: np.ndarray, instances: str = "paths", grid: BevGrid = BEV
) -> list[np.ndarray]:
    """A graph's centrelines in the planar ego frame of ego_to_world, clipped to grid, as instances.

    instances="paths": every root-to-leaf path of the clipped graph, concatenated (the
    path-wise centrelines of LaneGAP / MapTRv2); "pieces": every clipped line on its own.
    """
    if instances not in INSTANCES:
        raise ValueError(f"instances must be one of {INSTANCES}, got {instances!r}")
    parts, edges = _bev_parts(graph, ego_to_world, grid)
    if instances == "pieces":
        return parts
    return [np.concatenate([parts[p[0]]] + [parts[k][1:] for k in p[1:]]) for p in _paths(len(parts), edges)]


def keyframe_centerlines(
    graph: CenterlineGraph,
    ego_to_world: np.ndarray,
    min_length: float,
    instances: str = "paths",
    grid: BevGrid = BEV,
    num_points: int | None = NUM_POINTS,
) -> VectorMap:
    """A keyframe's CENTERLINE_CLASS elements (bev_instances): those shorter than min_length dropped,
    the rest resampled to num_points (None: kept as clipped)."""
    out = []
    for pts in bev_instances(graph, ego_to_world, instances, grid):
        if shapely.LineString(pts).length >= min_length:
            out.append(MapElement(CENTERLINE_CLASS, pts if num_points is None else resample_polyline(pts, num_points)))
    return VectorMap(tuple(out))


def corridor_mask(
    trajectories: Sequence[np.ndarray], ego_to_world: np.ndarray, radius: float, grid: BevGrid | None = None
) -> np.ndarray:
    """(H, W) bool: cells of `grid` (default pseudo_label_grid()) within radius of a world-frame trajectory."""
    grid = pseudo_label_grid() if grid is None else grid
    ego_from_world = np.linalg.inv(planar_pose(ego_to_world))
    lines = np.full(grid.shape, 255, np.uint8)
    shift = 4  # cv2 fixed-point sub-pixel bits
    for xy in trajectories:
        local = np.asarray(xy) @ ego_from_world[:2, :2].T + ego_from_world[:2, 2]
        rc = grid.xy_to_pixel(local)
        # cv2 points are (x = col, y = row) with pixel centres at integers
        pts = np.round((rc[:, ::-1] - 0.5) * (1 << shift)).astype(np.int32)
        cv2.polylines(lines, [pts], False, 0, thickness=1, lineType=cv2.LINE_8, shift=shift)
    dist = cv2.distanceTransform(lines, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)  # pixels to the nearest line pixel
    return dist * grid.resolution <= radius


# ----------------------------------------------------------------------------- world data


def world_centerlines(store: WorldStore, location: str) -> CenterlineGraph:
    """The location's GT lane graph: its map.json centrelines (world metres, driving direction), joined end to start."""
    path = store.root / location / "map.json"
    d = read_json(path)
    if not isinstance(d, dict) or "centerlines" not in d:
        raise DataError(f"{path}: missing field 'centerlines' (a world without lane centrelines)")
    out = []
    for i, line in enumerate(d["centerlines"]):
        pts = np.asarray(line, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1:] != (2,) or len(pts) < 2 or not np.isfinite(pts).all():
            raise DataError(f"{path}: field 'centerlines[{i}]' must be a finite (N >= 2, 2) list, got {pts.shape}")
        out.append(pts)
    return graph_from_polylines(out)


def _pose(frame, true_poses: bool) -> np.ndarray:
    return frame.ego_to_world_true if true_poses and frame.ego_to_world_true is not None else frame.ego_to_world


def gt_centerlines(
    store: WorldStore, split: str | None = None, tokens: Iterable[str] | None = None, instances: str = "paths"
) -> dict[str, VectorMap]:
    """Keyframe token -> the world's lane centrelines in its planar ego frame, clipped to the BEV range.

    As the map GT (gt.json), at the true pose where the world has one; instances as
    bev_instances (paths: MapTRv2's path-wise centreline GT). tokens limits the keyframes
    (default: every keyframe of the split).
    """
    wanted = None if tokens is None else set(tokens)
    out = {}
    for loc in store.locations():
        if split not in (None, loc.split):
            continue
        graph = None
        for token in loc.trips:
            for f in store.trip(loc.name, token).keyframes:
                if wanted is not None and f.token not in wanted:
                    continue
                graph = world_centerlines(store, loc.name) if graph is None else graph
                out[f.token] = keyframe_centerlines(graph, _pose(f, True), 0.0, instances, num_points=None)
    return out


def trip_trajectory(trip: Trip, true_poses: bool = False) -> np.ndarray:
    """(F, 2) world xy of every frame of a trip (recorded poses unless true_poses)."""
    return np.stack([_pose(f, true_poses)[:2, 3] for f in trip.frames])


# ----------------------------------------------------------------------------- the stage


def _store_key(store: WorldStore, recon_cfg, cfg: CenterlineConfig) -> dict:
    from mapping.labels.reconstruct import plan_groups  # noqa: PLC0415 (heavy: torch, engine.recon)

    groups = sorted(g.name for g in plan_groups(store, recon_cfg))
    return {"version": CENTERLINE_VERSION, "config": dataclasses.asdict(cfg), "groups": groups}


def centerline_store_root(store: WorldStore, recon_cfg, cfg: CenterlineConfig, data_root) -> Path:
    """Folder of the centreline store these configs make for this world (beside the map label stores)."""
    mode = "multi_trip" if recon_cfg.multi_trip else "single_trip"
    digest = config_hash(_store_key(store, recon_cfg, cfg))
    return Path(data_root) / "labels" / store.name / f"centerlines_{mode}-{digest}"


def label_group(trips: Sequence[Trip], cfg: CenterlineConfig) -> tuple[CenterlineGraph, dict[str, PseudoLabel]]:
    """The centreline graph of one group of trips and the label of each of their keyframes."""
    trajectories = [trip_trajectory(t, cfg.true_poses) for t in trips]
    graph = cluster_trajectories(trajectories, cfg)
    labels = {}
    for trip in trips:
        for f in trip.keyframes:
            pose = _pose(f, cfg.true_poses)
            vectors = keyframe_centerlines(graph, pose, cfg.min_length, cfg.instances)
            mask = corridor_mask(trajectories, pose, cfg.observed_radius)
            labels[f.token] = PseudoLabel(vectors, mask, float(mask.mean()))
    return graph, labels


def make_centerlines(store: WorldStore, recon_cfg, cfg: CenterlineConfig, data_root) -> LabelStore:
    """Centreline labels of every group of recon_cfg's grouping (reused when complete; resumes per group)."""
    from mapping.labels.reconstruct import plan_groups  # noqa: PLC0415

    root = centerline_store_root(store, recon_cfg, cfg, data_root)
    provenance = store.provenance.derived("centerlines", **_store_key(store, recon_cfg, cfg))
    if (root / "index.json").is_file():
        labels = LabelStore.open(root)
        if labels.provenance is not None:
            check(labels.provenance, provenance, f"centreline store {root}")
        return labels
    groups = plan_groups(store, recon_cfg)
    if not groups:
        raise ValueError(f"recon.splits {recon_cfg.splits}: no trips to label in {store.root}")
    coverage: dict[str, float] = {}
    for group in groups:
        marker = root / "groups" / f"{group.name}.json"
        if not marker.is_file():
            graph, labels = label_group([store.trip(group.location, t) for t in group.trips], cfg)
            for token, label in labels.items():
                write_label(root, token, label)
            lines = {"lines": graph.lines, "edges": graph.edges,
                     "trips": [[group.trips[i] for i in members] for members in graph.trips]}  # fmt: skip
            cov = {t: float(lab.coverage) for t, lab in labels.items()}
            atomic_write_json(marker, {"group": group.name, "location": group.location, "trips": list(group.trips),
                                       "coverage": cov, "graph": lines})  # fmt: skip
        coverage.update(read_json(marker)["coverage"])
    write_index(root, root.name.rsplit("-", 1)[-1], coverage, provenance=provenance)
    return LabelStore.open(root)


@dataclass(frozen=True)
class GroupGraph:
    """One group's centreline graph as its store marker holds it."""

    name: str
    location: str
    trips: tuple[str, ...]
    graph: CenterlineGraph  # world frame; graph.trips index into trips


def group_graphs(labels: LabelStore) -> list[GroupGraph]:
    """Every group's centreline graph from the store's group markers, by group name."""
    out = []
    for path in sorted((Path(labels.root) / "groups").glob("*.json")):
        d = read_json(path)
        try:
            trips, g = tuple(d["trips"]), d["graph"]
            graph = CenterlineGraph(
                tuple(np.asarray(p, dtype=np.float64) for p in g["lines"]),
                tuple((int(i), int(j)) for i, j in g["edges"]),
                tuple(tuple(trips.index(t) for t in members) for members in g["trips"]),
            )
            out.append(GroupGraph(str(d["group"]), str(d["location"]), trips, graph))
        except (KeyError, TypeError, ValueError) as e:
            raise DataError(f"{path}: not a centreline group marker ({e!r})") from e
    return out


def maximal_observed_runs(
    gt: Mapping[str, VectorMap], masks: Mapping[str, BevMask], contained: float = 0.5
) -> dict[str, list[ScoredElement]]:
    """Token -> the observed GT runs (mapping.eval.observed) that no longer observed run contains, score 1.

    A run is contained in another when its points lie within `contained` metres of it on
    average. Path-wise GT repeats a shared approach once per branch; in the corridor of a
    trajectory that took one branch, the others leave their approach as a run of its own.
    Labelling every maximal run exactly scores this set's recall: an upper bound for a
    labeller that gives one instance per path it saw (the set also keeps runs of lanes
    that cross the corridor, which no trajectory labels).
    """
    out = {}
    for token, vmap in gt.items():
        runs = mask_elements(vmap.elements, masks[token])
        lines = [shapely.LineString(r.points) for r in runs]
        keep = []
        for i, run in enumerate(runs):
            pts = shapely.points(resample_polyline(run.points, 100))
            inside_longer = any(
                (lines[j].length, -j) > (lines[i].length, -i) and shapely.distance(pts, lines[j]).mean() <= contained
                for j in range(len(runs))
            )
            if not inside_longer:
                keep.append(ScoredElement(int(run.cls), run.points, 1.0))
        out[token] = keep
    return out


def evaluate_centerlines(
    labels: LabelStore, store: WorldStore, instances: str = "paths", gt: Mapping[str, VectorMap] | None = None
) -> dict:
    """Centreline labels scored as predictions (score 1) against the world's centrelines: full range and observed.

    GT: gt_centerlines(instances) of the store's keyframes unless given; observed = the
    labels' corridor masks. Returns {"full", "observed", "observed_ceiling"
    (maximal_observed_runs scored in the observed area): ChamferApResult of the one class
    "centerline", "coverage": {token: m}}.
    """
    labels.check_data(store.provenance, "centreline store")
    gt = gt_centerlines(store, tokens=labels.tokens, instances=instances) if gt is None else gt
    preds, masks = {}, {}
    for token in gt:
        label = labels.read(token)
        preds[token] = [ScoredElement(int(e.cls), e.points, 1.0) for e in label.vectors.elements]
        masks[token] = BevMask(label.mask, labels.grid)
    kw = {"class_names": ("centerline",), "class_ids": (CENTERLINE_CLASS,)}
    return {
        "full": evaluate_chamfer_ap(preds, gt, **kw),
        "observed": evaluate_chamfer_ap(preds, gt, masks=masks, **kw),
        "observed_ceiling": evaluate_chamfer_ap(maximal_observed_runs(gt, masks), gt, masks=masks, **kw),
        "coverage": {t: labels.coverage[t] for t in gt},
    }
