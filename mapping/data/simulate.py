"""Simulate a synthetic world to disk (the format of mapping.data.store).

`simulate_world(cfg, data_root)` renders every trip of every location with the warp
sensor simulator and writes it atomically, trip by trip. A world folder is keyed by
the hash of its config (and of SIM_VERSION, bumped when the generator or renderer
changes what they produce), so a second run reuses it and an interrupted run resumes
at the first trip that is not complete.
"""

from __future__ import annotations

import dataclasses
import zlib
from pathlib import Path

import numpy as np
from tqdm import tqdm

from engine.kernels.device import cuda_available
from engine.sim.simulator import SensorSimulator
from mapping.data.io import (
    atomic_directory, atomic_write_json, config_hash, exclusive_lock, write_array, write_depth, write_image,
)  # fmt: skip
from mapping.data.records import Camera, Frame, Trip
from mapping.data.store import FORMAT_VERSION, WorldStore, vector_map_to_json, write_trip_json
from mapping.data.synthetic import (
    LocationScene, TripPlan, WorldConfig, build_location, gt_in_ego, make_lidar, make_rig, merge_meshes, plan_trips,
)  # fmt: skip
from mapping.data.synthetic.rig import LidarRig

SIM_VERSION = 2  # 2: turn arrows kept inside their lane (their heads reached the lane lines)
LIDAR_DIR = "LIDAR"


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda:0" if cuda_available() else "cpu"
    return device


def world_dir(cfg: WorldConfig, data_root: str | Path) -> Path:
    digest = config_hash({"sim_version": SIM_VERSION, "world": dataclasses.asdict(cfg)})
    return Path(data_root) / "worlds" / f"{cfg.name}-{digest}"


def frame_seed(cfg: WorldConfig, token: str) -> int:
    return (cfg.seed * 1_000_003 + zlib.crc32(token.encode())) % (2**31 - 1)


def _render_trip(
    out: Path, cfg: WorldConfig, loc: LocationScene, plan: TripPlan, cams: tuple[Camera, ...], lidar: LidarRig,
    device: str, bar: tqdm,
) -> Trip:
    sim = SensorSimulator(loc.ground, loc.objects, device)
    k = np.stack([c.intrinsics for c in cams])
    w, h = cams[0].width, cams[0].height
    frames = []
    for i in range(plan.num_frames):
        token = plan.frame_token(i)
        seed = frame_seed(cfg, token)
        pose = plan.ego_to_world_true[i]
        dynamic = merge_meshes(plan.parked, plan.dynamic_meshes(i))
        shot = sim.render_cameras(dynamic, np.stack([pose @ c.cam_to_ego for c in cams]), k, w, h, plan.lighting, pose, seed)
        images, labels, depths = {}, {}, {}
        for c, cam in enumerate(cams):
            images[cam.name] = f"{cam.name}/{token}.png"
            labels[cam.name] = f"{cam.name}/{token}_label.png"
            depths[cam.name] = f"{cam.name}/{token}_depth.png"
            write_image(out / images[cam.name], shot.rgb[c])
            write_image(out / labels[cam.name], shot.label[c])
            write_depth(out / depths[cam.name], shot.depth[c])
        pts = sim.render_lidar(dynamic, pose @ lidar.sensor_to_ego, lidar.elevations_deg, lidar.azimuth_steps,
                               lidar.max_range, lidar.range_noise_std, seed)  # fmt: skip
        ego_pts = pts.copy()
        ego_pts[:, :3] = pts[:, :3] @ lidar.sensor_to_ego[:3, :3].T + lidar.sensor_to_ego[:3, 3]
        lidar_ref = f"{LIDAR_DIR}/{token}.npy"
        write_array(out / lidar_ref, ego_pts.astype(np.float32))
        frames.append(
            Frame(token, float(plan.timestamps[i]), plan.ego_to_world[i], images, labels, depths, lidar_ref,
                  bool(plan.is_keyframe[i]), pose)  # fmt: skip
        )
        bar.update(1)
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
    todo = sum(p.num_frames for ps, loc in zip(plans, locations) for p in ps if not (root / loc.name / p.token).is_dir())
    with tqdm(total=todo, desc=f"simulate {root.name}", unit="frame", disable=not progress) as bar:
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
                    trip = _render_trip(tmp, cfg, loc, plan, cams, lidar, device, bar)
                    gt = {f.token: vector_map_to_json(gt_in_ego(loc, f.ego_to_world_true)) for f in trip.keyframes}
                    atomic_write_json(tmp / "gt.json", gt)
                    write_trip_json(tmp, trip)
    atomic_write_json(root / "world.json", {
        "version": FORMAT_VERSION,
        "sim_version": SIM_VERSION,
        "hash": root.name.rsplit("-", 1)[-1],
        "config": dataclasses.asdict(cfg),
        "locations": [{"name": loc.name, "split": loc.split, "trips": [p.token for p in ps]} for loc, ps in zip(locations, plans)],
    })  # fmt: skip
    return WorldStore.open(root)
