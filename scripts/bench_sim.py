"""Benchmark the sensor simulator: rays per second of cameras (with / without shadows) and LiDAR.

Scene (full size): a 200 m x 200 m ground (heights every 0.5 m, rasters at 0.05 m) with a
four-way road cross, gentle elevation, ~1000 static boxes (buildings, trees, poles,
parked cars) off the road and 30 moving vehicles that move every frame (their mesh
is refit inside each timed render), a nuScenes-like six-camera rig at 800x225 and a
32-beam LiDAR with 1800 azimuth steps. `--small` shrinks everything for a CPU run.

Timings are end to end per call (validation, dynamic mesh update, one kernel launch,
copy back to the host), medians over `--repeats` after `--warmup` calls; on CUDA the
GPU time of the ray-casting kernel alone is reported too (warp's activity timing). Camera rays
counts primary rays (one per pixel); shadow rays come on top. The baseline of the
ratio column is the camera render without shadows, measured in the same process.

    PYTHONPATH=. python scripts/bench_sim.py --device cuda --out bench_sim_cuda.json
    PYTHONPATH=. python scripts/bench_sim.py --device cpu --small
"""

from __future__ import annotations

import argparse
import itertools
import statistics

import numpy as np
import warp as wp

from benchmarks.harness import Stopwatch, device_name, sample_times, write_json
from engine.kernels.device import init_warp
from engine.sim.scene import GroundSurface, Lighting, TriangleMeshes
from engine.sim.simulator import SensorSimulator

ROAD, SIDEWALK, TERRAIN, DASHED = 21, 24, 63, 35
BUILDING, VEGETATION, POLE, CAR = 27, 64, 85, 108
_CORNERS = np.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], dtype=np.float64)
_QUADS = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
_BOX_TRIS = np.array([[q[0], q[1], q[2]] for q in _QUADS] + [[q[0], q[2], q[3]] for q in _QUADS], dtype=np.int32)


def make_ground(size: float, raster_res: float, height_res: float) -> GroundSurface:
    n = int(round(size / raster_res))
    c = (np.arange(n) + 0.5) * raster_res - size / 2  # texel centres, world = local here
    x, y = np.meshgrid(c, c)
    label = np.full((n, n), TERRAIN, np.uint8)
    near = np.minimum(np.abs(x), np.abs(y))
    label[near < 12.0] = SIDEWALK
    label[near < 9.0] = ROAD
    dashes = ((np.abs(y) < 0.08) & (np.mod(x, 9.0) < 3.0)) | ((np.abs(x) < 0.08) & (np.mod(y, 9.0) < 3.0))
    label[dashes & (near < 9.0)] = DASHED
    palette = {ROAD: (55, 55, 60), SIDEWALK: (150, 145, 140), TERRAIN: (70, 110, 50), DASHED: (230, 230, 225)}
    albedo = np.zeros((n, n, 3), np.uint8)
    for k, rgb in palette.items():
        albedo[label == k] = rgb
    m = int(round(size / height_res)) + 1
    v = np.arange(m) * height_res - size / 2
    hx, hy = np.meshgrid(v, v)
    height = 0.002 * hx + 0.15 * np.sin(hx / 37.0) * np.cos(hy / 29.0) - 0.05 * np.minimum(np.abs(hy), 9.0) / 9.0
    return GroundSurface(np.array([-size / 2, -size / 2]), raster_res, label, albedo, height_res, height.astype(np.float32))


def boxes_to_meshes(lo: np.ndarray, hi: np.ndarray, labels: np.ndarray, rng) -> TriangleMeshes:
    vertices = lo[:, None, :] + _CORNERS[None] * (hi - lo)[:, None, :]
    faces = _BOX_TRIS[None] + 8 * np.arange(len(lo))[:, None, None]
    return TriangleMeshes(
        vertices=vertices.reshape(-1, 3).astype(np.float32),
        faces=faces.reshape(-1, 3).astype(np.int32),
        face_object=np.repeat(np.arange(len(lo), dtype=np.int32), len(_BOX_TRIS)),
        object_label=labels.astype(np.uint8),
        object_albedo=rng.integers(40, 220, (len(lo), 3)).astype(np.uint8),
    )


def make_static(size: float, count: int, rng) -> TriangleMeshes:
    kinds = rng.choice(4, count, p=[0.25, 0.3, 0.25, 0.2])  # building, tree, pole, parked car
    dims = np.array([[12.0, 10.0, 9.0], [2.5, 2.5, 6.0], [0.3, 0.3, 7.0], [4.5, 1.9, 1.5]])[kinds]
    dims *= rng.uniform(0.7, 1.4, (count, 3))
    # Distance of the box centre from the road's centre line: buildings and trees beyond the
    # sidewalk, poles on it, parked cars along the curb.
    offset = np.array([25.0, 14.0, 10.5, 7.9])[kinds] + rng.random(count) * np.array([40.0, 30.0, 1.0, 0.0])[kinds]
    along = rng.uniform(-size / 2 + 10, size / 2 - 10, count)
    side = rng.choice([-1.0, 1.0], count)
    on_x_road = rng.random(count) < 0.5  # next to the road along x, else the one along y
    cx = np.where(on_x_road, along, side * offset)
    cy = np.where(on_x_road, side * offset, along)
    # Keep the cross's junction clear as a real intersection would be.
    cx = np.where(np.abs(cx) < 12, cx + np.sign(cx + 1e-9) * 12, cx)
    lo = np.stack([cx - dims[:, 0] / 2, cy - dims[:, 1] / 2, np.full(count, -0.5)], -1)
    hi = np.stack([cx + dims[:, 0] / 2, cy + dims[:, 1] / 2, dims[:, 2]], -1)
    labels = np.array([BUILDING, VEGETATION, POLE, CAR])[kinds]
    return boxes_to_meshes(lo, hi, labels, rng)


def make_dynamic(count: int, phase: float, rng_seed: int = 5) -> TriangleMeshes:
    rng = np.random.default_rng(rng_seed)
    lane = rng.choice([-5.0, -1.8, 1.8, 5.0], count)
    along = np.mod(rng.uniform(-90, 90, count) + phase * np.sign(lane), 180.0) - 90.0
    lo = np.stack([along - 2.3, lane - 0.95, np.full(count, -0.3)], -1)
    hi = np.stack([along + 2.3, lane + 0.95, np.full(count, 1.6)], -1)
    return boxes_to_meshes(lo, hi, np.full(count, CAR), rng)


def camera_rig(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Six cameras (front, front-left, back-left, back, back-right, front-right), nuScenes-like."""
    yaws = np.deg2rad([0.0, 55.0, 110.0, 180.0, -110.0, -55.0])
    fovs = np.deg2rad([70.0, 70.0, 70.0, 110.0, 70.0, 70.0])
    poses, ks = [], []
    for yaw, fov in zip(yaws, fovs):
        z = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        x = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        pose = np.eye(4)
        pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        pose[:3, 3] = [1.5 + 0.5 * np.cos(yaw), 0.5 * np.sin(yaw), 1.6]
        poses.append(pose)
        f = width / 2 / np.tan(fov / 2)
        # The upper half of an 800x450 image is cropped: the principal point sits near the top row.
        ks.append(np.array([[f, 0.0, width / 2], [0.0, f, 0.1 * height], [0.0, 0.0, 1.0]]))
    return np.stack(poses), np.stack(ks)


def kernel_timed(fn, warmup: int, repeats: int, device, kernel: str) -> tuple[float, float | None]:
    """Median wall time per synchronised call of fn(i) (benchmarks.harness), and on CUDA the mean GPU
    time of `kernel` per call (warp's kernel timing, over the timed calls)."""
    calls = itertools.count()
    timing = (lambda: wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)) if device.is_cuda else None
    times = sample_times(lambda: fn(next(calls)), str(device), warmup, repeats, after_warmup=timing)
    kernel_s = None
    if device.is_cuda:
        events = wp.timing_end()
        kernel_s = sum(e.elapsed for e in events if kernel in e.name) / 1e3 / repeats
    return statistics.median(times), kernel_s


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None, help="warp device, e.g. cpu or cuda:0 (default: cuda when present)")
    ap.add_argument("--small", action="store_true", help="CPU-sized scene and images")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args(argv)
    init_warp()
    device = wp.get_device(args.device or ("cuda" if wp.is_cuda_available() else "cpu"))
    rng = np.random.default_rng(0)

    if args.small:
        size, raster_res, height_res, n_static, n_dyn, w, h, beams, steps = 100.0, 0.1, 1.0, 250, 10, 200, 56, 32, 360
    else:
        size, raster_res, height_res, n_static, n_dyn, w, h, beams, steps = 200.0, 0.05, 0.5, 1000, 30, 800, 225, 32, 1800
    ground = make_ground(size, raster_res, height_res)
    static = make_static(size, n_static, rng)
    with Stopwatch(str(device)) as build:
        sim = SensorSimulator(ground, static, str(device))
    build_s = build.seconds

    ego = np.eye(4)
    ego[:3, 3] = [-20.0, -1.8, 0.0]
    rig, ks = camera_rig(w, h)
    cams = ego @ rig
    day = Lighting(np.array([0.4, 0.3, 0.866]), 1.0, 0.35, np.array([0.7, 0.8, 0.9]), 0.0, 1.4, 0.01, False)
    day_shadow = Lighting(day.sun_direction, 1.0, 0.35, day.sky_colour, 0.0, 1.4, 0.01, True)
    night = Lighting(np.array([0.0, 0.0, -1.0]), 0.0, 0.03, np.array([0.02, 0.02, 0.05]), 1.0, 4.0, 0.02, True)
    lidar_pose = ego.copy()
    lidar_pose[:3, 3] += [1.0, 0.0, 1.9]
    elevations = np.linspace(-30.0, 10.0, beams)

    def cameras(lighting):
        return lambda i: sim.render_cameras(make_dynamic(n_dyn, 0.5 * i), cams, ks, w, h, lighting, ego, seed=i)

    frame = cameras(day)(0)
    cam_rays = frame.rgb.shape[0] * h * w
    lidar_rays = beams * steps
    def lidar(i):
        return sim.render_lidar(make_dynamic(n_dyn, 0.5 * i), lidar_pose, elevations, steps, 80.0, 0.02, seed=i)

    timing = (args.warmup, args.repeats, device)
    rows = [
        ("camera, no shadows", *kernel_timed(cameras(day), *timing, "render_cameras_kernel"), cam_rays),
        ("camera, sun shadows", *kernel_timed(cameras(day_shadow), *timing, "render_cameras_kernel"), cam_rays),
        ("camera, night + headlights", *kernel_timed(cameras(night), *timing, "render_cameras_kernel"), cam_rays),
        ("lidar", *kernel_timed(lidar, *timing, "cast_lidar_kernel"), lidar_rays),
    ]
    base = rows[0][1]
    results = {
        "device": str(device),
        "device_name": device.name,
        "host": device_name("cpu"),
        "small": args.small,
        "scene": {
            "ground_m": size,
            "ground_triangles": 2 * (ground.height.shape[0] - 1) * (ground.height.shape[1] - 1),
            "static_boxes": n_static,
            "dynamic_boxes": n_dyn,
            "cameras": int(frame.rgb.shape[0]),
            "image": [w, h],
            "lidar": [beams, steps],
        },
        "simulator_build_s": build_s,
        "sky_fraction": float((frame.depth == 0).mean()),
        "rows": [
            {
                "case": name,
                "median_s": t,
                "kernel_s": kt,
                "rays": rays,
                "rays_per_s": rays / t,
                "kernel_rays_per_s": rays / kt if kt else None,
                "ratio_to_baseline": t / base,
            }
            for name, t, kt, rays in rows
        ],
    }
    write_json(args.out, results)
    print(f"device {device} ({device.name}); scene {results['scene']}; build {build_s:.2f} s; sky {results['sky_fraction']:.2f}")
    print(f"{'case':<28} {'median ms':>10} {'kernel ms':>10} {'rays':>10} {'Mrays/s':>9} {'kernel Mrays/s':>15} {'x base':>7}")
    for r in results["rows"]:
        kms = f"{1e3 * r['kernel_s']:.3f}" if r["kernel_s"] else "-"
        kr = f"{r['kernel_rays_per_s'] / 1e6:.1f}" if r["kernel_rays_per_s"] else "-"
        print(
            f"{r['case']:<28} {1e3 * r['median_s']:>10.2f} {kms:>10} {r['rays']:>10d} "
            f"{r['rays_per_s'] / 1e6:>9.3f} {kr:>15} {r['ratio_to_baseline']:>7.2f}"
        )
    return results


if __name__ == "__main__":
    main()
