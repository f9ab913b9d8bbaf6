"""Simulate a synthetic world to disk (the format of mapping.data.store).

`simulate_world(cfg, data_root)` renders every trip of every location with the warp
sensor simulator and writes it atomically, trip by trip. A world folder is keyed by
the hash of its config (and of SIM_VERSION, bumped when the generator or renderer
changes what they produce), so a second run reuses it and an interrupted run resumes
at the first trip that is not complete.

A world whose config differs from a simulated one's only in `records_only` fields
(mapping.data.synthetic.config: the trips' alignment error, the GT annotation) renders
nothing: its trips hard-link the other world's sensor files (images, labels, depths,
LiDAR) and write their own records (trip.json with the recorded poses, gt.json, map.json).
The renderer is deterministic, so the linked files are those a render would write.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import zlib
from pathlib import Path

import numpy as np
from tqdm import tqdm

from engine.kernels.device import cuda_available
from engine.sim.simulator import SensorSimulator
from mapping.data.io import (
    DataError, atomic_directory, atomic_write_json, config_hash, exclusive_lock, read_json, write_array, write_depth,
    write_image,
)  # fmt: skip
from mapping.data.records import Camera, Frame, Trip
from mapping.data.store import FORMAT_VERSION, WorldStore, vector_map_to_json, write_trip_json
from mapping.data.synthetic import (
    LocationScene, TripPlan, WorldConfig, build_location, gt_in_ego, make_lidar, make_rig, merge_meshes, plan_trips,
)  # fmt: skip
from mapping.data.synthetic.config import marked_paths
from mapping.data.synthetic.rig import LidarRig

SIM_VERSION = 2  # 2: turn arrows kept inside their lane (their heads reached the lane lines)
LIDAR_DIR = "LIDAR"


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda:0" if cuda_available() else "cpu"
    return device


RECORD_FILES = ("trip.json", "gt.json")  # per trip folder; every other file there is sensor data


def _drop(d: dict, path: str) -> None:
    *parents, leaf = path.split(".")
    for p in parents:
        d = d.get(p, {})
    d.pop(leaf, None)


def _get(d: dict, path: str):
    for p in path.split("."):
        d = d[p]
    return d


def world_key(cfg: WorldConfig) -> dict:
    """What names a world folder: fields added after worlds existed enter only when set (config docstring)."""
    d, default = dataclasses.asdict(cfg), dataclasses.asdict(WorldConfig())
    for path in marked_paths(WorldConfig, "keyed_when_set"):
        if _get(d, path) == _get(default, path):
            _drop(d, path)
    return {"sim_version": SIM_VERSION, "world": d}


def sensor_key(config: dict, sim_version: int) -> str:
    """Hash of what the rendered sensor data depends on: a world config (as a dict) without its records_only fields."""
    d = json.loads(json.dumps(config))  # a deep copy of plain values
    for path in marked_paths(WorldConfig, "records_only"):
        _drop(d, path)
    return config_hash({"sim_version": sim_version, "world": d})


def world_dir(cfg: WorldConfig, data_root: str | Path) -> Path:
    return Path(data_root) / "worlds" / f"{cfg.name}-{config_hash(world_key(cfg))}"


def _sensor_donor(cfg: WorldConfig, root: Path) -> Path | None:
    """A complete world beside root with the same sensor data (records_only fields aside), or None."""
    mine = sensor_key(dataclasses.asdict(cfg), SIM_VERSION)
    for meta_path in sorted(root.parent.glob("*/world.json")):
        if meta_path.parent == root:
            continue
        try:
            meta = read_json(meta_path)
            if sensor_key(meta["config"], meta["sim_version"]) == mine:
                return meta_path.parent
        except (DataError, KeyError, TypeError):
            continue  # a foreign or older folder: never a donor
    return None


def _link_sensors(donor_trip: Path, out: Path) -> None:
    """Hard-link (copy where links fail) every sensor file of a donor trip folder into out."""
    for src in donor_trip.rglob("*"):
        if src.is_dir() or (src.parent == donor_trip and src.name in RECORD_FILES):
            continue
        dst = out / src.relative_to(donor_trip)
        dst.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)


def frame_seed(cfg: WorldConfig, token: str) -> int:
    return (cfg.seed * 1_000_003 + zlib.crc32(token.encode())) % (2**31 - 1)


def _render_trip(
    out: Path, cfg: WorldConfig, loc: LocationScene, plan: TripPlan, cams: tuple[Camera, ...], lidar: LidarRig,
    device: str, bar: tqdm,
) -> Trip:
    sim = SensorSimulator(loc.ground, loc.objects, device)
    k = np.stack([c.intrinsics for c in cams])
    w, h = cams[0].width, cams[0].height
    trip = _trip_record(loc, plan, cams)
    for i, frame in enumerate(trip.frames):
        seed = frame_seed(cfg, frame.token)
        pose = plan.ego_to_world_true[i]
        dynamic = merge_meshes(plan.parked, plan.dynamic_meshes(i))
        shot = sim.render_cameras(dynamic, np.stack([pose @ c.cam_to_ego for c in cams]), k, w, h, plan.lighting, pose, seed)
        for c, cam in enumerate(cams):
            write_image(out / frame.images[cam.name], shot.rgb[c])
            write_image(out / frame.labels[cam.name], shot.label[c])
            write_depth(out / frame.depths[cam.name], shot.depth[c])
        pts = sim.render_lidar(dynamic, pose @ lidar.sensor_to_ego, lidar.elevations_deg, lidar.azimuth_steps,
                               lidar.max_range, lidar.range_noise_std, seed)  # fmt: skip
        ego_pts = pts.copy()
        ego_pts[:, :3] = pts[:, :3] @ lidar.sensor_to_ego[:3, :3].T + lidar.sensor_to_ego[:3, 3]
        write_array(out / frame.lidar, ego_pts.astype(np.float32))
        bar.update(1)
    return trip


def _trip_record(loc: LocationScene, plan: TripPlan, cams: tuple[Camera, ...]) -> Trip:
    """The trip's record: recorded and true poses, and the sensor files' names (relative to the trip folder)."""
    frames = []
    for i in range(plan.num_frames):
        token = plan.frame_token(i)
        images = {cam.name: f"{cam.name}/{token}.png" for cam in cams}
        labels = {cam.name: f"{cam.name}/{token}_label.png" for cam in cams}
        depths = {cam.name: f"{cam.name}/{token}_depth.png" for cam in cams}
        frames.append(Frame(token, float(plan.timestamps[i]), plan.ego_to_world[i], images, labels, depths,
                            f"{LIDAR_DIR}/{token}.npy", bool(plan.is_keyframe[i]), plan.ego_to_world_true[i]))
    return Trip(plan.token, loc.name, cams, tuple(frames), plan.time_of_day)


def simulate_world(cfg: WorldConfig, data_root: str | Path, device: str = "auto", progress: bool = True) -> WorldStore:
    """Render the world (or reuse it) and return the store."""
    root = world_dir(cfg, data_root)
    if (root / "world.json").is_file():
        return WorldStore.open(root)
    # one process renders; others asking for the same world (torchrun ranks, multirun jobs) wait
    with exclusive_lock(root.parent / f".{root.name}.lock"):
        if (root / "world.json").is_file():
            return WorldStore.open(root)
        return _simulate(cfg, root, device, progress)


def _simulate(cfg: WorldConfig, root: Path, device: str, progress: bool) -> WorldStore:
    device = resolve_device(device)
    cams, lidar = make_rig(cfg), make_lidar(cfg)
    locations = [build_location(cfg, i) for i in range(cfg.locations.count)]
    plans = [plan_trips(cfg, loc) for loc in locations]
    donor = _sensor_donor(cfg, root)
    todo = sum(p.num_frames for ps, loc in zip(plans, locations) for p in ps if not (root / loc.name / p.token).is_dir())
    desc = f"simulate {root.name}" + (f" (sensors of {donor.name})" if donor else "")
    with tqdm(total=todo, desc=desc, unit="frame", disable=not progress) as bar:
        for loc, loc_plans in zip(locations, plans):
            atomic_write_json(root / loc.name / "map.json", {
                "elements": vector_map_to_json(loc.map_world),
                "centerlines": [np.asarray(c).round(4).tolist() for c in loc.centerlines],
            })  # fmt: skip
            for plan in loc_plans:
                final = root / loc.name / plan.token
                if final.is_dir():
                    continue  # finished by an earlier run
                with atomic_directory(final) as tmp:
                    if donor is not None and (donor / loc.name / plan.token).is_dir():
                        _link_sensors(donor / loc.name / plan.token, tmp)
                        trip = _trip_record(loc, plan, cams)
                        bar.update(plan.num_frames)
                    else:
                        trip = _render_trip(tmp, cfg, loc, plan, cams, lidar, device, bar)
                    gt = {f.token: vector_map_to_json(gt_in_ego(loc, f.ego_to_world_true)) for f in trip.keyframes}
                    atomic_write_json(tmp / "gt.json", gt)
                    write_trip_json(tmp, trip)
    atomic_write_json(root / "world.json", {
        "version": FORMAT_VERSION,
        "sim_version": SIM_VERSION,
        "hash": root.name.rsplit("-", 1)[-1],
        "config": world_key(cfg)["world"],  # what the folder's hash covers (WorldStore.open checks it)
        "sensors": sensor_key(dataclasses.asdict(cfg), SIM_VERSION),
        **({"sensors_from": donor.name} if donor else {}),
        "locations": [{"name": loc.name, "split": loc.split, "trips": [p.token for p in ps]} for loc, ps in zip(locations, plans)],
    })  # fmt: skip
    return WorldStore.open(root)
