"""Geometric estimate of pseudo-label BEV coverage from trajectories alone (no images, no reconstruction).

The surfel field keeps the cells within `radius` (L-infinity, world axes) of any ego position of
its group (engine.recon.field), so a keyframe's label can only be observed where the BEV range
(mapping.conventions.BEV, ego frame at the keyframe's recorded planar pose) meets that corridor.
`corridor_coverage` is that fraction, an upper bound of the label's coverage m: the segmenter's
mask (vehicles, buildings, vegetation), unrendered cells and post-processing remove a share of it,
which `CoverageComparison` measures against a real label store so that a world can be designed
on the CPU before any GPU time is spent (mapping.report: world=bench).

Groups follow mapping.labels.reconstruct.plan_groups: one per trip (single-trip), or the trips of
one location and split whose recorded positions come within group_distance (engine.recon.field.
group_trips, chunks of max_trips).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter

from engine.recon.field import group_trips
from mapping.conventions import BEV, BevGrid

ESTIMATE_RESOLUTION = 0.25  # m per cell of the BEV grid the corridor is sampled on (240 x 120)
CORRIDOR_RESOLUTION = 0.05  # m per cell of the world raster of the corridor (the field's 5 cm spacing)


@dataclass(frozen=True)
class TripTrack:
    """What coverage depends on for one trip: its recorded poses and which frames are keyframes."""

    token: str
    location: str
    split: str
    poses: np.ndarray  # (F, 4, 4) recorded ego_to_world of every frame (keyframes and sweeps), float64
    keyframe_tokens: tuple[str, ...]  # (K,)
    keyframe_index: np.ndarray  # (K,) int frame index of each keyframe in poses

    def __post_init__(self) -> None:
        poses = np.asarray(self.poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
            raise ValueError(f"trip {self.token}: poses must be (F, 4, 4) with F >= 1, got {poses.shape}")
        index = np.asarray(self.keyframe_index, dtype=np.int64)
        if index.shape != (len(self.keyframe_tokens),) or (len(index) and (index.min() < 0 or index.max() >= len(poses))):
            raise ValueError(f"trip {self.token}: keyframe_index must hold one frame index in [0, {len(poses)}) "
                             f"per keyframe token, got {index.tolist()} for {len(self.keyframe_tokens)} tokens")
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "keyframe_index", index)
        object.__setattr__(self, "keyframe_tokens", tuple(self.keyframe_tokens))


def tracks_from_store(store) -> list[TripTrack]:
    """The trips of a simulated world (mapping.data.store.WorldStore or any DataStore)."""
    out = []
    for loc in store.locations():
        for token in loc.trips:
            trip = store.trip(loc.name, token)
            keys = [i for i, f in enumerate(trip.frames) if f.is_keyframe]
            out.append(TripTrack(token, loc.name, loc.split, np.stack([f.ego_to_world for f in trip.frames]),
                                 tuple(trip.frames[i].token for i in keys), np.array(keys)))  # fmt: skip
    return out


def tracks_from_plans(cfg) -> list[TripTrack]:
    """The trips a WorldConfig would simulate, from trip planning alone (no rendering): seconds a location."""
    from mapping.data.synthetic.location import build_location  # noqa: PLC0415 (world generator: shapely, ground)
    from mapping.data.synthetic.trips import plan_trips  # noqa: PLC0415

    out = []
    for i in range(cfg.locations.count):
        loc = build_location(cfg, i)
        for plan in plan_trips(cfg, loc):
            keys = np.flatnonzero(plan.is_keyframe)
            out.append(TripTrack(plan.token, loc.name, loc.split, plan.ego_to_world,
                                 tuple(plan.frame_token(int(k)) for k in keys), keys))  # fmt: skip
    return out


def _bev_points(grid: BevGrid) -> np.ndarray:
    return grid.cell_centres_xy().reshape(-1, 2)


def corridor_coverage(group_poses: Sequence[np.ndarray], keyframe_poses: np.ndarray, radius: float,
                      grid: BevGrid | None = None, resolution: float = CORRIDOR_RESOLUTION) -> np.ndarray:  # fmt: skip
    """(K,) share of each keyframe's BEV range within L-inf `radius` of a position of the group.

    group_poses: (F_i, 4, 4) per trip of the group; keyframe_poses: (K, 4, 4), rendered at their
    planar pose (xy, yaw) as the BEV renders are. The corridor is rasterised in the world at
    `resolution` (each position's cell dilated by a square of floor(radius / resolution) cells, so
    within resolution / 2 of the exact L-inf distance) and looked up at the BEV grid's cell centres.
    """
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    grid = BEV.with_resolution(ESTIMATE_RESOLUTION) if grid is None else grid
    xy = np.concatenate([np.asarray(p, np.float64)[:, :2, 3] for p in group_poses])
    half = int(np.floor(radius / resolution))
    origin = xy.min(0) - (half + 2) * resolution
    cells = np.floor((xy - origin) / resolution).astype(np.int64)
    shape = tuple(int(n) for n in cells.max(0) + half + 3)
    raster = np.zeros(shape, bool)
    raster[cells[:, 0], cells[:, 1]] = True
    raster = maximum_filter(raster, size=2 * half + 1, mode="constant")
    pts = _bev_points(grid)
    kp = np.asarray(keyframe_poses, np.float64).reshape(-1, 4, 4)
    out = np.empty(len(kp))
    for k, pose in enumerate(kp):
        yaw = np.arctan2(pose[1, 0], pose[0, 0])
        c, s = np.cos(yaw), np.sin(yaw)
        world = pts @ np.array([[c, s], [-s, c]]) + pose[:2, 3]
        idx = np.floor((world - origin) / resolution).astype(np.int64)
        inside = (idx >= 0).all(1) & (idx[:, 0] < shape[0]) & (idx[:, 1] < shape[1])
        hit = np.zeros(len(idx), bool)
        hit[inside] = raster[idx[inside, 0], idx[inside, 1]]
        out[k] = float(hit.mean())
    return out


@dataclass(frozen=True)
class CoverageEstimate:
    """Per keyframe: the corridor coverage of its single-trip and of its multi-trip group."""

    tokens: tuple[str, ...]  # (K,) keyframe tokens
    splits: tuple[str, ...]  # (K,)
    single: np.ndarray  # (K,) in [0, 1]
    multi: np.ndarray  # (K,) in [0, 1]
    multi_groups: int  # number of multi-trip groups

    def select(self, split: str | None) -> np.ndarray:
        """(K,) bool of the keyframes of a split (None / "all": every keyframe)."""
        return np.array([split in (None, "all") or s == split for s in self.splits], bool)


def estimate_coverage(tracks: Iterable[TripTrack], radius: float = 7.0, group_distance: float = 20.0,
                      max_trips: int = 50, grid: BevGrid | None = None) -> CoverageEstimate:  # fmt: skip
    """Single- and multi-trip corridor coverage of every keyframe (groups as plan_groups makes them)."""
    tracks = list(tracks)
    if not tracks:
        raise ValueError("no trips to estimate coverage for")
    by_token = {t.token: t for t in tracks}
    single = {t.token: corridor_coverage([t.poses], t.poses[t.keyframe_index], radius, grid) for t in tracks}
    multi: dict[str, np.ndarray] = {}
    groups = 0
    for location in sorted({t.location for t in tracks}):
        mine = [t for t in tracks if t.location == location]
        traj = {t.token: t.poses[:, :3, 3] for t in mine}
        for group in group_trips(traj, {t.token: t.split for t in mine}, group_distance, max_trips):
            groups += 1
            poses = [by_token[g].poses for g in group]
            for g in group:
                t = by_token[g]
                multi[g] = corridor_coverage(poses, t.poses[t.keyframe_index], radius, grid)
    tokens = tuple(k for t in tracks for k in t.keyframe_tokens)
    splits = tuple(t.split for t in tracks for _ in t.keyframe_tokens)
    return CoverageEstimate(tokens, splits, np.concatenate([single[t.token] for t in tracks]),
                            np.concatenate([multi[t.token] for t in tracks]), groups)  # fmt: skip


def coverage_shares(values: np.ndarray, thresholds: Sequence[float] = (0.3, 0.5)) -> dict[str, float]:
    """Mean, median and the share of keyframes at or above each threshold (the paper's tau_m)."""
    v = np.asarray(values, float)
    if v.size == 0:
        return {"n": 0, "mean": float("nan"), "median": float("nan"), **{f">={t:g}": float("nan") for t in thresholds}}
    return {"n": int(v.size), "mean": float(v.mean()), "median": float(np.median(v)),
            **{f">={t:g}": float((v >= t).mean()) for t in thresholds}}  # fmt: skip


def histogram(values: np.ndarray, bins: int = 10) -> np.ndarray:
    """(bins,) keyframe counts over coverage [0, 1] in equal bins (the last one closed)."""
    return np.histogram(np.clip(np.asarray(values, float), 0.0, 1.0), bins=bins, range=(0.0, 1.0))[0]


@dataclass(frozen=True)
class CoverageComparison:
    """Corridor estimate against a label store's real coverage m, keyframe by keyframe."""

    n: int
    estimate_mean: float
    real_mean: float
    ratio: float  # real_mean / estimate_mean: the share of the corridor a label observes on average
    correlation: float  # Pearson r over keyframes
    mean_abs_error: float  # |ratio x estimate - real|, averaged
    estimate_over_real: float  # share of keyframes whose estimate >= real (the bound holds)

    @staticmethod
    def of(estimate: Mapping[str, float], real: Mapping[str, float]) -> "CoverageComparison":
        tokens = sorted(set(estimate) & set(real))
        if not tokens:
            raise ValueError("the estimate and the label store share no keyframe token")
        e = np.array([estimate[t] for t in tokens])
        r = np.array([real[t] for t in tokens])
        ratio = float(r.mean() / e.mean()) if e.mean() > 0 else float("nan")
        corr = float(np.corrcoef(e, r)[0, 1]) if len(tokens) > 1 and e.std() > 0 and r.std() > 0 else float("nan")
        return CoverageComparison(len(tokens), float(e.mean()), float(r.mean()), ratio, corr,
                                  float(np.abs(ratio * e - r).mean()), float((e >= r - 1e-9).mean()))  # fmt: skip
