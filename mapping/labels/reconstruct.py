"""Reconstruction stage: trips -> optimised surfel field -> per-keyframe BEV renders (Hydra group `recon`).

`reconstruct_group(store, group, recon_cfg, seg_cfg, data_root)` loads the group's images,
cached segmentations (mapping.labels.segment_cache) and road LiDAR returns, optimises a
surfel field (engine.recon) and renders every keyframe's BEV at its recorded planar pose
(xy, yaw) over bev_grid(recon_cfg): the BEV range at recon.bev_resolution, padded by a
4 m margin (PSEUDO_LABEL_PAD_PX at 20 px/m). A group is one trip, or
(recon.multi_trip) trips of one location and split whose trajectories come within
recon.group_distance, capped at recon.max_trips; all use their recorded poses in the
location's world frame, so multi-trip misalignment stays in the data.

With true_poses (synthetic worlds) the true poses replace the recorded ones everywhere,
in a group folder named <group>-true-poses: a diagnostic of what misalignment costs.
The reconstruction runs in a local frame (world minus the mean trip position) so float32
keeps millimetres; BEV heights are world z. Layout::

    <data_root>/recon/<world folder>/<hash>/<group>/
        checkpoint.pt          while optimising (resumable; removed when the field is stored)
        field.pt               the optimised surfel parameters, kept: renders at other settings reuse them
        field.json             written after field.pt: group, location, trips, poses, origin, stats, provenance
        bev-<render hash>/     one folder per render setting (recon.bev_*, grid, margin):
            <keyframe>.npz     classes (H, W) uint8, observed (H, W) bool, rgb (H, W, 3) uint8, height (H, W) float32
            index.json         written last: render settings, keyframes {token: {trip, file, coverage}}, stats,
                               provenance

The provenance records (mapping.data.provenance: the data, this folder's key, the group and
its trips; a render's adds the field's record and its settings) are checked when a field or
render is reused.

<hash> covers what the optimisation depends on (ReconConfig.optimisation_dict: not the
bev_* fields) and the segmentation cache it read, so a new BEV resolution or threshold
re-renders from field.pt and never re-optimises. field.json and index.json are the records
FieldRecord and RenderRecord of mapping.labels.records; a GroupResult joins them.

`reconstruct_groups` runs many groups: up to `concurrent` are optimised together (their steps
interleaved, engine.recon.optimize.OptimiseRun; on CUDA each one's step graph replays on its
own stream, so groups of small images keep the GPU busy), the next group's images and
segmentations load in a thread meanwhile, and BEV files are written by `io_workers` threads.
Each group computes what it computes alone.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import dataclasses
import io
import os
import threading
import time
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from engine.recon.bev import BevRender, render_bev
from engine.recon.config import ReconConfig
from engine.recon.field import build_surfel_grid, group_trips
from engine.recon.model import SurfelModel
from engine.recon.optimize import LOSS_NAMES, OptimiseRun, Reconstruction, make_reconstruction
from engine.recon.views import ReconViews, make_views, resize_view
from mapping.conventions import BEV, NUM_ROAD_CLASSES, PSEUDO_LABEL_PAD_PX, PSEUDO_LABEL_RESOLUTION, BevGrid
from mapping.data.io import (
    DataError, atomic_write_bytes, atomic_write_json, config_hash, confined, read_image, read_json,
)  # fmt: skip
from mapping.data.checkpoint import load_checkpoint
from mapping.data.provenance import Provenance, check, optional
from mapping.data.records import Trip
from mapping.data.store import WorldStore
from mapping.data.synthetic.gt import planar_pose
from mapping.labels.records import (
    RECON_VERSION, FieldRecord, FieldStats, GroupResult, KeyframeRender, RenderGrid, RenderRecord, RenderSettings,
    RenderStats, StoredBev,
)  # fmt: skip
from mapping.labels.segment_cache import read_segmentation, segment_trip, segmentation_root
from mapping.semantics.segmenters import SegmenterConfig

FIELD_FILE = "field.pt"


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
    """Folder of the optimised fields of these configs (independent of the bev_* render settings)."""
    seg = segmentation_root(store, seg_cfg, recon_cfg, data_root).name
    key = {"version": RECON_VERSION, "recon": recon_cfg.optimisation_dict(), "segmentation": seg}
    return Path(data_root) / "recon" / store.name / config_hash(key)


def _local(pose: np.ndarray, origin: np.ndarray) -> np.ndarray:
    out = np.array(pose, dtype=np.float64)
    out[..., :3, 3] -= origin
    return out


def load_views(store: WorldStore, trips: list[Trip], seg_dirs: list[Path], origin: np.ndarray,
               device: str | torch.device, width: int = 0, crop_top: float = 0.0) -> ReconViews:
    """Every image of every frame (keyframes and sweeps) of the trips; exposure group = (trip, camera).

    Each image is placed at its own capture pose (Frame.pose_of: nuScenes cameras fire at different
    times) and fitted to `width` / `crop_top` (recon.image_width / crop_top; engine.recon.views.resize_view).
    """
    images, segs, ks, c2w, groups = [], [], [], [], []
    for ti, (trip, seg_dir) in enumerate(zip(trips, seg_dirs)):
        for frame in trip.frames:
            for ci, cam in enumerate(trip.cameras):
                if cam.name not in frame.images:  # nuScenes sweeps: no image of this camera close enough in time
                    continue
                img = read_image(store.path(frame.images[cam.name]), rgb=True)
                seg = read_segmentation(seg_dir, frame.token, cam.name)
                if img.shape[:2] != (cam.height, cam.width) or seg.shape != img.shape[:2]:
                    raise DataError(f"{store.path(frame.images[cam.name])}: image {img.shape[:2]} / segmentation "
                                    f"{seg.shape} do not match camera {cam.name} ({cam.height}, {cam.width})")
                img, seg, k = resize_view(img, seg, cam.intrinsics, width, crop_top)
                images.append(img)
                segs.append(seg)
                ks.append(k)
                c2w.append(_local(frame.pose_of(cam.name) @ cam.cam_to_ego, origin))
                groups.append(ti * len(trip.cameras) + ci)
    sizes = {im.shape for im in images}
    if len(sizes) != 1:
        raise DataError(f"trips {[t.token for t in trips]}: images of several sizes {sorted(sizes)}; resize them first")
    return make_views(np.stack(images), np.stack(segs), np.stack(ks), np.stack(c2w), np.array(groups), device,
                      num_exposures=sum(len(t.cameras) for t in trips))


def load_lidar(store: WorldStore, trips: list[Trip], origin: np.ndarray) -> np.ndarray | None:
    """(Q, 3) local-frame ground LiDAR returns (DataStore.ground_lidar) of every frame (recorded poses), or None
    without LiDAR."""
    pts = []
    for trip in trips:
        for frame in trip.frames:
            if frame.lidar is None:
                continue
            ground = store.ground_lidar(frame)  # (Q, 3) ego frame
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
    """Peak resident memory (CPU, sampled every 20 ms from /proc) or peak CUDA allocation of a block, in MiB.

    reset=False (CUDA): the process's peak since it was last reset (blocks that overlap other work)."""

    def __init__(self, device: torch.device, reset: bool = True):
        self.device, self.peak_mib, self._stop, self.reset = device, 0.0, threading.Event(), reset

    @staticmethod
    def _rss_mib() -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    def _sample(self) -> None:
        while not self._stop.wait(0.02):
            self.peak_mib = max(self.peak_mib, self._rss_mib())

    def __enter__(self) -> "PeakMemory":
        if self.device.type == "cuda":
            if self.reset:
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


BEV_ZIP_LEVEL = 1  # deflate level of the stored renders: 3x faster to write than savez_compressed's 6, 9 % larger


def _write_bev(path: Path, r: BevRender) -> None:
    """classes, observed, rgb, height as an .npz (what np.load and StoredBev.read read), written atomically."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=BEV_ZIP_LEVEL) as zf:
        for name in StoredBev.FIELDS:
            with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(getattr(r, name)), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


def bev_grid(recon_cfg: ReconConfig) -> tuple[BevGrid, int]:
    """The unpadded BEV grid at recon.bev_resolution and its render margin in pixels (4 m)."""
    pad_m = PSEUDO_LABEL_PAD_PX * PSEUDO_LABEL_RESOLUTION
    return BEV.with_resolution(recon_cfg.bev_resolution), int(round(pad_m / recon_cfg.bev_resolution))


def render_settings(recon_cfg: ReconConfig, grid: BevGrid, pad_px: int) -> RenderSettings:
    """Everything a group's BEV renders depend on besides the optimised field (its JSON keys bev-<hash>)."""
    return RenderSettings(RenderGrid(tuple(grid.x_range), tuple(grid.y_range), grid.resolution, pad_px),
                          recon_cfg.bev_alpha_threshold, recon_cfg.bev_camera_height)


def _provenances(store: WorldStore, group: ReconGroup, out: Path, true_poses: bool,
                 name: str) -> tuple[Provenance, Provenance]:
    """What a group's field and its render `name` are built from (the data, the reconstruction folder's key,
    the group and its trips; the render adds the field's record and its settings)."""
    field = store.provenance.derived("reconstruction", cache=out.parent.name, group=group.name,
                                     trips=list(group.trips), poses="true" if true_poses else "recorded")
    return field, field.derived("bev", reconstruction=field.digest, render=name)


def _read_checked(path: Path, expected: Provenance, record):
    """A field.json / render index.json as its record, after checking what it was built from (when it records
    it: before anything else, so a folder of other data is refused as such)."""
    d = read_json(path)
    found = optional(d, str(path))
    if found is not None:
        check(found, expected, str(path))
    return record.from_json(d, str(path))


def _read_field(out: Path, expected: Provenance) -> FieldRecord:
    return _read_checked(out / "field.json", expected, FieldRecord)


def _read_result(out: Path, name: str, field_prov: Provenance, render_prov: Provenance) -> GroupResult:
    field = _read_field(out, field_prov)
    return GroupResult(out, field, _read_checked(out / name / "index.json", render_prov, RenderRecord))


def _save_field(path: Path, model: SurfelModel) -> None:
    """The parameters only: xy and the neighbour table are rebuilt from the poses (build_surfel_grid)."""
    buf = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in model.named_parameters()}, buf)
    atomic_write_bytes(path, buf.getvalue())


def _load_field(path: Path, poses: np.ndarray, cfg: ReconConfig, device: torch.device) -> SurfelModel:
    model = SurfelModel(build_surfel_grid(poses, cfg.spacing, cfg.radius), NUM_ROAD_CLASSES,
                        opacity_init=cfg.opacity_init, scale_init=cfg.scale_init, device=device)
    state = load_checkpoint(path, "surfel field", map_location=device)
    mine = {k: tuple(v.shape) for k, v in model.named_parameters()}
    got = {k: tuple(v.shape) for k, v in state.items()} if isinstance(state, dict) else None
    if got != mine:
        raise DataError(f"{path}: parameters {got} do not match the field these poses make {mine}")
    with torch.no_grad():
        for k, p in model.named_parameters():
            p.copy_(state[k])
    return model


def _render(out: Path, name: str, settings: RenderSettings, model: SurfelModel, trips: list[Trip],
            origin: np.ndarray, recon_cfg: ReconConfig, provenance: Provenance,
            io_pool: cf.Executor | None = None) -> RenderRecord:
    """Render and store every keyframe's BEV (files written by io_pool's threads when given), then index.json."""
    grid, pad_px = settings.grid.grid(), settings.grid.pad_px
    padded, keyframes, writes = grid.padded(pad_px), {}, []
    t0 = time.perf_counter()
    with torch.no_grad():
        for trip in trips:
            for f in trip.keyframes:
                r = render_bev(model, bev_pose(f.ego_to_world, origin), padded, pad_px,
                               alpha_threshold=recon_cfg.bev_alpha_threshold, camera_height=recon_cfg.bev_camera_height)
                r = dataclasses.replace(r, height=r.height + np.float32(origin[2]))
                path = out / name / f"{f.token}.npz"
                if io_pool is None:
                    _write_bev(path, r)
                else:
                    writes.append(io_pool.submit(_write_bev, path, r))
                keyframes[f.token] = KeyframeRender(trip.token, f"{name}/{f.token}.npz", r.coverage)
    for w in writes:
        w.result()  # re-raises a failed write
    seconds = time.perf_counter() - t0
    render = RenderRecord(name, settings, keyframes, RenderStats(seconds, seconds / max(len(keyframes), 1)),
                          provenance=provenance)
    atomic_write_json(out / name / "index.json", render.to_json())
    return render


@dataclass
class _Job:
    """A group being optimised: its inputs, its reconstruction and the run that steps it."""

    group: ReconGroup
    out: Path
    trips: list[Trip]
    origin: np.ndarray
    recon: Reconstruction
    run: OptimiseRun
    segment_seconds: float
    load_seconds: float
    memory: PeakMemory | None  # per-group peak memory (one group at a time only)
    provenance: tuple[Provenance, Provenance]  # of the field and of the render (_provenances)


def _group_folder(store, group: ReconGroup, recon_cfg, seg_cfg, data_root, true_poses: bool) -> Path:
    return recon_root(store, recon_cfg, seg_cfg, data_root) / (group.name + ("-true-poses" if true_poses else ""))


def _prepare(store: WorldStore, group: ReconGroup, recon_cfg: ReconConfig, seg_cfg: SegmenterConfig, data_root,
             device: torch.device, true_poses: bool, measure_memory: bool, name: str) -> _Job:
    """Segment (or reuse) the group's trips, load its views and LiDAR, make its reconstruction."""
    out = _group_folder(store, group, recon_cfg, seg_cfg, data_root, true_poses)
    trips = [with_poses(store.trip(group.location, t), true_poses) for t in group.trips]
    t0 = time.perf_counter()
    seg_dirs = [segment_trip(store, t, seg_cfg, recon_cfg, data_root) for t in trips]
    t_seg = time.perf_counter() - t0
    origin = np.concatenate([t.positions() for t in trips]).mean(0)
    memory = PeakMemory(device).__enter__() if measure_memory else None
    t0 = time.perf_counter()
    views = load_views(store, trips, seg_dirs, origin, device, recon_cfg.image_width, recon_cfg.crop_top)
    poses = np.concatenate([_local(np.stack([f.ego_to_world for f in t.frames]), origin) for t in trips])
    recon = make_reconstruction(poses, views, recon_cfg, load_lidar(store, trips, origin), NUM_ROAD_CLASSES)
    t_load = time.perf_counter() - t0
    return _Job(group, out, trips, origin, recon, OptimiseRun(recon, out / "checkpoint.pt"), t_seg, t_load, memory,
                _provenances(store, group, out, true_poses, name))


def _finish(job: _Job, name: str, settings: RenderSettings, recon_cfg: ReconConfig, concurrent: int,
            process_memory: PeakMemory | None, io_pool, true_poses: bool, device: torch.device) -> GroupResult:
    """After the group's last step: stats, BEV renders, the field and field.json, the checkpoint removed."""
    optimised = job.run.finish(concurrent)
    field_prov, render_prov = job.provenance
    render = _render(job.out, name, settings, job.recon.model, job.trips, job.origin, recon_cfg, render_prov, io_pool)
    if job.memory is not None:
        job.memory.__exit__(None, None, None)
        peak = job.memory.peak_mib
    else:  # groups overlapped: the process's peak so far
        process_memory.__exit__(None, None, None)
        peak = process_memory.peak_mib
    r = job.recon
    stats = FieldStats(optimised, job.segment_seconds, job.load_seconds, peak, r.model.num_surfels, r.views.num_views,
                       str(device), r.use_lidar)
    g = job.group
    field = FieldRecord(g.name, g.location, tuple(g.trips), "true" if true_poses else "recorded",
                        tuple(float(x) for x in job.origin), FIELD_FILE, stats, provenance=field_prov)
    _save_field(job.out / FIELD_FILE, r.model)
    atomic_write_json(job.out / "field.json", field.to_json())
    (job.out / "checkpoint.pt").unlink(missing_ok=True)
    return GroupResult(job.out, field, render)


def _resolve_grid(recon_cfg: ReconConfig, grid: BevGrid | None, pad_px: int | None) -> tuple[BevGrid, int]:
    default_grid, default_pad = bev_grid(recon_cfg)
    grid = default_grid if grid is None else grid
    pad_px = int(round(default_pad * default_grid.resolution / grid.resolution)) if pad_px is None else pad_px
    return grid, pad_px


def reconstruct_groups(store: WorldStore, groups: list[ReconGroup], recon_cfg: ReconConfig,
                       seg_cfg: SegmenterConfig, data_root, device: str | torch.device = "cpu", progress: bool = True,
                       grid: BevGrid | None = None, pad_px: int | None = None, true_poses: bool = False, *,
                       concurrent: int = 1, io_workers: int = 0) -> Iterator[GroupResult]:
    """reconstruct_group for each group, yielding results as groups finish (stored ones first).

    concurrent: groups optimised together (each one's steps exactly as alone); above 1 the next
    group loads in a thread while the others step, and peak memory is the process's (not per group).
    io_workers: threads writing BEV files (0: written in this thread).
    """
    if concurrent < 1 or io_workers < 0:
        raise ValueError(f"concurrent must be >= 1 and io_workers >= 0, got {concurrent} / {io_workers}")
    grid, pad_px = _resolve_grid(recon_cfg, grid, pad_px)
    settings = render_settings(recon_cfg, grid, pad_px)
    name = f"bev-{config_hash(settings.to_json(), 8)}"
    device = torch.device(device)
    todo = collections.deque()
    for group in groups:
        out = _group_folder(store, group, recon_cfg, seg_cfg, data_root, true_poses)
        field_prov, render_prov = _provenances(store, group, out, true_poses, name)
        if (out / "field.json").is_file() and (out / name / "index.json").is_file():
            yield _read_result(out, name, field_prov, render_prov)
        elif (out / "field.json").is_file():  # optimised before: render the new settings from the stored field
            field = _read_field(out, field_prov)
            origin = np.asarray(field.origin, dtype=np.float64)
            trips = [with_poses(store.trip(group.location, t), true_poses) for t in group.trips]
            poses = np.concatenate([_local(np.stack([f.ego_to_world for f in t.frames]), origin) for t in trips])
            model = _load_field(out / FIELD_FILE, poses, recon_cfg, device)
            yield GroupResult(out, field, _render(out, name, settings, model, trips, origin, recon_cfg, render_prov))
        else:
            todo.append(group)
    if not todo:
        return
    from tqdm import tqdm  # noqa: PLC0415 (only the optimisation loop shows progress)

    overlap = concurrent > 1
    prep = lambda g: _prepare(store, g, recon_cfg, seg_cfg, data_root, device, true_poses, not overlap,  # noqa: E731
                              name)
    loader = cf.ThreadPoolExecutor(1, thread_name_prefix="recon-load") if overlap else None
    io_pool = cf.ThreadPoolExecutor(io_workers, thread_name_prefix="bev-write") if io_workers else None
    process_memory = PeakMemory(device, reset=False).__enter__() if overlap else None
    next_job: cf.Future | None = None
    active: list[_Job] = []
    bar = tqdm(total=0, desc=todo[0].name if len(todo) == 1 else "recon", unit="it", disable=not progress,
               leave=False)
    try:
        while todo or next_job is not None or active:
            while len(active) < concurrent and (todo or next_job is not None):
                job = next_job.result() if next_job is not None else prep(todo.popleft())
                next_job = loader.submit(prep, todo.popleft()) if loader is not None and todo else None
                bar.total += job.recon.total_steps
                bar.update(job.recon.step_index)
                active.append(job)
            started = [job for job in active if job.run.running]
            for job in started:
                job.run.start()
            for job in started:
                job.run.end()
                bar.update(1)
            r = active[0].recon
            if len(active) == 1 and r.step_index % r.cfg.log_every == 0:  # (a host sync: only every log_every)
                bar.set_postfix({n: f"{x:.4g}" for n, x in zip(LOSS_NAMES, r.ema.tolist())}, refresh=False)
            for job in [j for j in active if not j.run.running]:
                active.remove(job)
                yield _finish(job, name, settings, recon_cfg, concurrent, process_memory, io_pool, true_poses, device)
    finally:
        bar.close()
        if loader is not None:
            loader.shutdown(wait=True, cancel_futures=True)
        if io_pool is not None:
            io_pool.shutdown(wait=True)


def reconstruct_group(store: WorldStore, group: ReconGroup, recon_cfg: ReconConfig, seg_cfg: SegmenterConfig,
                      data_root, device: str | torch.device = "cpu", progress: bool = True,
                      grid: BevGrid | None = None, pad_px: int | None = None,
                      true_poses: bool = False) -> GroupResult:
    """Reconstruct one group (or reuse its stored field) and render every keyframe's BEV (or reuse the renders).

    grid / pad_px: the unpadded BEV grid and margin; None = bev_grid(recon_cfg).
    """
    (result,) = reconstruct_groups(store, [group], recon_cfg, seg_cfg, data_root, device, progress, grid, pad_px,
                                   true_poses)
    return result


def reconstruct_world(store: WorldStore, recon_cfg: ReconConfig, seg_cfg: SegmenterConfig, data_root,
                      device: str | torch.device = "cpu", progress: bool = True,
                      true_poses: bool = False, concurrent: int = 1) -> list[GroupResult]:
    """Every group of recon_cfg.splits (single- or multi-trip by recon_cfg.multi_trip), finished ones reused."""
    return list(reconstruct_groups(store, plan_groups(store, recon_cfg), recon_cfg, seg_cfg, data_root, device,
                                   progress, true_poses=true_poses, concurrent=concurrent))
