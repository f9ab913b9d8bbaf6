"""Reconstruction stage: trips -> optimised surfel field -> per-keyframe BEV renders (Hydra group `recon`).

`reconstruct_group(store, group, recon_cfg, seg_cfg, data_root)` loads the group's images,
cached segmentations (mapping.labels.segment_cache) and road LiDAR returns, optimises a
surfel field (engine.recon) and renders every keyframe's BEV at its recorded planar pose
(xy, yaw) over pseudo_label_grid().padded(PSEUDO_LABEL_PAD_PX). A group is one trip, or
(recon.multi_trip) trips of one location and split whose trajectories come within
recon.group_distance, capped at recon.max_trips; all use their recorded poses in the
location's world frame, so multi-trip misalignment stays in the data.

With true_poses (synthetic worlds) the true poses replace the recorded ones everywhere,
in a group folder named <group>-true-poses: a diagnostic of what misalignment costs.
The reconstruction runs in a local frame (world minus the mean trip position) so float32
keeps millimetres; BEV heights are world z. Layout::

    <data_root>/recon/<world folder>/<hash>/<group>/
        checkpoint.pt          while optimising (resumable; removed when the group is done)
        bev/<keyframe>.npz     classes (H, W) uint8, observed (H, W) bool, rgb (H, W, 3) uint8, height (H, W) float32
        index.json             written last: group, trips, keyframes {token: {trip, file, coverage}}, stats

<hash> covers the reconstruction config and the segmentation cache it read.
"""

from __future__ import annotations

import dataclasses
import io
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from engine.recon.bev import BevRender, render_bev
from engine.recon.config import ReconConfig
from engine.recon.field import group_trips
from engine.recon.optimize import make_reconstruction, optimise
from engine.recon.views import ReconViews, make_views
from mapping.conventions import NUM_ROAD_CLASSES, PSEUDO_LABEL_PAD_PX, BevGrid, pseudo_label_grid
from mapping.data.io import (
    DataError, atomic_write_bytes, atomic_write_json, config_hash, read_array, read_image, read_json,
)  # fmt: skip
from mapping.data.records import Trip
from mapping.data.store import WorldStore
from mapping.data.synthetic.gt import planar_pose
from mapping.labels.segment_cache import read_segmentation, segment_trip, segmentation_root
from mapping.semantics.segmenters import SegmenterConfig

RECON_VERSION = 1
LIDAR_GROUND_COLUMN = 4  # (P, 5) x y z intensity is_ground in the ego frame (mapping.data.store)


@dataclass(frozen=True)
class ReconGroup:
    """Trips reconstructed together."""

    name: str  # folder name: the trip token, or <location>-multi-<hash of the trip tokens>
    location: str
    trips: tuple[str, ...]


def plan_groups(store: WorldStore, cfg: ReconConfig) -> list[ReconGroup]:
    """Single-trip groups, or multi-trip groups per location (splits never mix), for cfg.splits."""
    out = []
    for loc in store.locations():
        if loc.split not in cfg.splits:
            continue
        if not cfg.multi_trip:
            out.extend(ReconGroup(t, loc.name, (t,)) for t in loc.trips)
            continue
        traj = {t: store.trip(loc.name, t).positions() for t in loc.trips}
        for tokens in group_trips(traj, {t: loc.split for t in traj}, cfg.group_distance, cfg.max_trips):
            out.append(ReconGroup(f"{loc.name}-multi-{config_hash(sorted(tokens), 8)}", loc.name, tuple(tokens)))
    return out


def with_poses(trip: Trip, true_poses: bool) -> Trip:
    """The trip as reconstructed: its recorded poses, or (true_poses, synthetic worlds) the true ones."""
    if not true_poses:
        return trip
    if any(f.ego_to_world_true is None for f in trip.frames):
        raise DataError(f"trip {trip.token}: true_poses needs the frames' true poses (a synthetic world)")
    return dataclasses.replace(trip, frames=tuple(dataclasses.replace(f, ego_to_world=f.ego_to_world_true)
                                                  for f in trip.frames))


def recon_root(store: WorldStore, recon_cfg: ReconConfig, seg_cfg: SegmenterConfig, data_root) -> Path:
    seg = segmentation_root(store, seg_cfg, recon_cfg, data_root).name
    key = {"version": RECON_VERSION, "recon": recon_cfg.optimisation_dict(), "segmentation": seg}
    return Path(data_root) / "recon" / store.root.name / config_hash(key)


def _local(pose: np.ndarray, origin: np.ndarray) -> np.ndarray:
    out = np.array(pose, dtype=np.float64)
    out[..., :3, 3] -= origin
    return out


def load_views(store: WorldStore, trips: list[Trip], seg_dirs: list[Path], origin: np.ndarray,
               device: str | torch.device) -> ReconViews:
    """Every image of every frame (keyframes and sweeps) of the trips; exposure group = (trip, camera)."""
    images, segs, ks, c2w, groups = [], [], [], [], []
    for ti, (trip, seg_dir) in enumerate(zip(trips, seg_dirs)):
        for frame in trip.frames:
            for ci, cam in enumerate(trip.cameras):
                img = read_image(store.path(frame.images[cam.name]), rgb=True)
                seg = read_segmentation(seg_dir, frame.token, cam.name)
                if img.shape[:2] != (cam.height, cam.width) or seg.shape != img.shape[:2]:
                    raise DataError(f"{store.path(frame.images[cam.name])}: image {img.shape[:2]} / segmentation "
                                    f"{seg.shape} do not match camera {cam.name} ({cam.height}, {cam.width})")
                images.append(img)
                segs.append(seg)
                ks.append(cam.intrinsics)
                c2w.append(_local(frame.ego_to_world @ cam.cam_to_ego, origin))
                groups.append(ti * len(trip.cameras) + ci)
    sizes = {im.shape for im in images}
    if len(sizes) != 1:
        raise DataError(f"trips {[t.token for t in trips]}: images of several sizes {sorted(sizes)}; resize them first")
    return make_views(np.stack(images), np.stack(segs), np.stack(ks), np.stack(c2w), np.array(groups), device,
                      num_exposures=sum(len(t.cameras) for t in trips))


def load_lidar(store: WorldStore, trips: list[Trip], origin: np.ndarray) -> np.ndarray | None:
    """(Q, 3) local-frame road LiDAR returns of every frame (recorded poses), or None without LiDAR."""
    pts = []
    for trip in trips:
        for frame in trip.frames:
            if frame.lidar is None:
                continue
            scan = read_array(store.path(frame.lidar), ndim=2)
            if scan.shape[1] <= LIDAR_GROUND_COLUMN:
                raise DataError(f"{store.path(frame.lidar)}: expected (P, 5) x y z intensity is_ground, "
                                f"got {scan.shape}")
            ground = scan[scan[:, LIDAR_GROUND_COLUMN] > 0.5, :3].astype(np.float64)
            pose = _local(frame.ego_to_world, origin)
            pts.append(ground @ pose[:3, :3].T + pose[:3, 3])
    return np.concatenate(pts) if pts else None


def bev_pose(ego_to_world: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(4, 4) planar (xy, yaw) pose at the ego's height, in the local frame."""
    p = planar_pose(ego_to_world)
    out = np.eye(4)
    out[:2, :2], out[:2, 3], out[2, 3] = p[:2, :2], p[:2, 2], ego_to_world[2, 3]
    return _local(out, origin)


class PeakMemory:
    """Peak resident memory (CPU, sampled every 20 ms from /proc) or peak CUDA allocation of a block, in MiB."""

    def __init__(self, device: torch.device):
        self.device, self.peak_mib, self._stop = device, 0.0, threading.Event()

    @staticmethod
    def _rss_mib() -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    def _sample(self) -> None:
        while not self._stop.wait(0.02):
            self.peak_mib = max(self.peak_mib, self._rss_mib())

    def __enter__(self) -> "PeakMemory":
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
        else:
            self.peak_mib = self._rss_mib()
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        if self.device.type == "cuda":
            self.peak_mib = torch.cuda.max_memory_allocated(self.device) / 2**20
        else:
            self._stop.set()
            self._thread.join()
            self.peak_mib = max(self.peak_mib, self._rss_mib())


def _write_bev(path: Path, r: BevRender) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, classes=r.classes, observed=r.observed, rgb=r.rgb, height=r.height)
    atomic_write_bytes(path, buf.getvalue())


def read_bev(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """classes, observed, rgb, height of one stored BEV render."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in ("classes", "observed", "rgb", "height")}
    except (OSError, ValueError, KeyError, EOFError) as e:
        raise DataError(f"{path}: not a readable BEV render ({e})") from e


@dataclass(frozen=True)
class GroupResult:
    """A finished group's folder and index."""

    root: Path
    index: dict

    def bev(self, token: str) -> dict[str, np.ndarray]:
        entry = self.index["keyframes"].get(token)
        if entry is None:
            raise KeyError(f"{self.root / 'index.json'}: no keyframe {token!r}")
        return read_bev(self.root / entry["file"])


def reconstruct_group(store: WorldStore, group: ReconGroup, recon_cfg: ReconConfig, seg_cfg: SegmenterConfig,
                      data_root, device: str | torch.device = "cpu", progress: bool = True,
                      grid: BevGrid | None = None, pad_px: int = PSEUDO_LABEL_PAD_PX,
                      true_poses: bool = False) -> GroupResult:
    """Reconstruct one group (or reuse its finished folder) and render every keyframe's BEV."""
    grid = pseudo_label_grid() if grid is None else grid
    padded = grid.padded(pad_px)
    out = recon_root(store, recon_cfg, seg_cfg, data_root) / (group.name + ("-true-poses" if true_poses else ""))
    if (out / "index.json").is_file():
        return GroupResult(out, read_json(out / "index.json"))
    device = torch.device(device)
    trips = [with_poses(store.trip(group.location, t), true_poses) for t in group.trips]
    seg_dirs = [segment_trip(store, t, seg_cfg, recon_cfg, data_root) for t in trips]
    origin = np.concatenate([t.positions() for t in trips]).mean(0)
    with PeakMemory(device) as mem:
        t0 = time.perf_counter()
        views = load_views(store, trips, seg_dirs, origin, device)
        poses = np.concatenate([_local(np.stack([f.ego_to_world for f in t.frames]), origin) for t in trips])
        recon = make_reconstruction(poses, views, recon_cfg, load_lidar(store, trips, origin), NUM_ROAD_CLASSES)
        t_load = time.perf_counter() - t0
        stats = optimise(recon, out / "checkpoint.pt", progress=progress, desc=group.name)
        t1, keyframes = time.perf_counter(), {}
        for trip in trips:
            for f in trip.keyframes:
                r = render_bev(recon.model, bev_pose(f.ego_to_world, origin), padded, pad_px,
                               alpha_threshold=recon_cfg.bev_alpha_threshold, camera_height=recon_cfg.bev_camera_height)
                r = dataclasses.replace(r, height=r.height + np.float32(origin[2]))
                _write_bev(out / "bev" / f"{f.token}.npz", r)
                keyframes[f.token] = {"trip": trip.token, "file": f"bev/{f.token}.npz", "coverage": r.coverage}
        t_bev = time.perf_counter() - t1
    stats.update(load_seconds=t_load, bev_seconds=t_bev, bev_per_keyframe_s=t_bev / max(len(keyframes), 1),
                 peak_memory_mib=mem.peak_mib, num_surfels=recon.model.num_surfels, num_views=views.num_views,
                 device=str(device), lidar=recon.use_lidar)
    index = {"version": RECON_VERSION, "group": group.name, "location": group.location, "trips": list(group.trips),
             "poses": "true" if true_poses else "recorded",
             "origin": origin.tolist(), "grid": {"x_range": list(grid.x_range), "y_range": list(grid.y_range),
                                                 "resolution": grid.resolution, "pad_px": pad_px},
             "keyframes": keyframes, "stats": stats}
    atomic_write_json(out / "index.json", index)
    (out / "checkpoint.pt").unlink(missing_ok=True)
    return GroupResult(out, index)


def reconstruct_world(store: WorldStore, recon_cfg: ReconConfig, seg_cfg: SegmenterConfig, data_root,
                      device: str | torch.device = "cpu", progress: bool = True,
                      true_poses: bool = False) -> list[GroupResult]:
    """Every group of recon_cfg.splits (single- or multi-trip by recon_cfg.multi_trip), finished ones reused."""
    return [reconstruct_group(store, g, recon_cfg, seg_cfg, data_root, device, progress, true_poses=true_poses)
            for g in plan_groups(store, recon_cfg)]
