"""A spinning multi-beam LiDAR by ray casting.

LiDAR frame: x forward, y left, z up (as the ego frame), metres. Beam b at elevation
elevations_deg[b] (positive up) fires at azimuths 2 pi k / azimuth_steps, k = 0..A-1,
counter-clockwise from +x seen from above; the sweep is instantaneous (no motion
distortion). Ray i = k * B + b, so returns come column by column as a spinning
sensor emits them. A return is kept when the true range is <= max_range; its range
then gets Gaussian noise range_noise_std (seeded: rand_init(seed, i)) and the point
is placed at that range along the beam.

Points are (P, 5) float32: x, y, z in the LiDAR frame, intensity in [0, 1], is_ground
(1.0 for returns from the ground surface, 0.0 for objects). Intensity is the surface's
luminance (Rec. 709 weights of the albedo) times (0.25 + 0.75 |cos incidence|): bright
paint returns more than asphalt, grazing returns less.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from engine.sim.raycast import HIT_GROUND, HIT_NONE, GroundRasters, ObjectTable, SceneIds, surface_of, trace_closest

# Rendering is not differentiated: skip adjoint code generation (faster compiles).
wp.set_module_options({"enable_backward": False})

LIDAR_FIELDS = ("x", "y", "z", "intensity", "is_ground")


@wp.kernel
def cast_lidar_kernel(
    ids: SceneIds,
    ground: GroundRasters,
    statics: ObjectTable,
    dynamics: ObjectTable,
    rot: wp.mat33,  # local_from_lidar rotation
    origin: wp.vec3,  # local frame
    beam_dirs: wp.array(dtype=wp.vec3),  # (A * B,) unit, LiDAR frame
    max_range: float,
    range_noise_std: float,
    seed: int,
    points: wp.array2d(dtype=wp.float32),
    valid: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    d_lidar = beam_dirs[i]
    d = rot @ d_lidar
    hit = trace_closest(ids, origin, d, max_range)
    valid[i] = 0
    if hit.kind != HIT_NONE:
        p = origin + d * hit.t
        surf = surface_of(hit, p, ground, statics, dynamics)
        lum = 0.2126 * surf.albedo[0] + 0.7152 * surf.albedo[1] + 0.0722 * surf.albedo[2]
        r = hit.t
        if range_noise_std > 0.0:
            state = wp.rand_init(seed, i)
            r = wp.max(r + range_noise_std * wp.randn(state), 0.0)
        q = d_lidar * r
        points[i, 0] = q[0]
        points[i, 1] = q[1]
        points[i, 2] = q[2]
        points[i, 3] = lum * (0.25 + 0.75 * wp.abs(wp.dot(hit.normal, d)))
        points[i, 4] = wp.where(hit.kind == HIT_GROUND, 1.0, 0.0)
        valid[i] = 1


def beam_directions(elevations_deg: np.ndarray, azimuth_steps: int) -> np.ndarray:
    """(A * B, 3) unit directions in the LiDAR frame, ray i = k * B + b."""
    el = np.deg2rad(np.asarray(elevations_deg, dtype=np.float64))
    az = 2.0 * np.pi * np.arange(azimuth_steps) / azimuth_steps
    ce, se = np.cos(el)[None, :], np.sin(el)[None, :]
    dirs = np.stack([ce * np.cos(az)[:, None], ce * np.sin(az)[:, None], np.broadcast_to(se, (len(az), len(el)))], -1)
    return dirs.reshape(-1, 3)


def check_lidar(world_from_lidar, elevations_deg, azimuth_steps, max_range, range_noise_std) -> np.ndarray:
    """Validated elevations (B,) float64; ValueError naming the argument otherwise."""
    if not isinstance(world_from_lidar, np.ndarray) or world_from_lidar.shape != (4, 4):
        raise ValueError(f"world_from_lidar must be (4, 4), got {getattr(world_from_lidar, 'shape', None)}")
    rot = world_from_lidar[:3, :3]
    if not np.all(np.isfinite(world_from_lidar)) or np.abs(rot.T @ rot - np.eye(3)).max() > 1e-4:
        raise ValueError("world_from_lidar must be finite with an orthonormal rotation")
    el = np.asarray(elevations_deg, dtype=np.float64)
    if el.ndim != 1 or len(el) == 0 or not np.all(np.abs(el) < 90.0):
        raise ValueError(f"elevations_deg must be (B>=1,) within (-90, 90) degrees, got {el}")
    if not isinstance(azimuth_steps, (int, np.integer)) or azimuth_steps < 1:
        raise ValueError(f"azimuth_steps must be a positive int, got {azimuth_steps!r}")
    if not max_range > 0:
        raise ValueError(f"max_range must be > 0 m, got {max_range!r}")
    if not range_noise_std >= 0:
        raise ValueError(f"range_noise_std must be >= 0 m, got {range_noise_std!r}")
    return el


def launch_lidar(
    ids: SceneIds,
    ground: GroundRasters,
    statics: ObjectTable,
    dynamics: ObjectTable,
    local_from_lidar: np.ndarray,
    beam_dirs: wp.array,
    max_range: float,
    range_noise_std: float,
    seed: int,
    device,
) -> np.ndarray:
    """Cast every beam in one launch; compact the returns on the host (order kept)."""
    n = beam_dirs.shape[0]
    points = wp.empty((n, len(LIDAR_FIELDS)), dtype=wp.float32, device=device)
    valid = wp.empty(n, dtype=wp.int32, device=device)
    wp.launch(
        cast_lidar_kernel,
        dim=n,
        inputs=[
            ids,
            ground,
            statics,
            dynamics,
            wp.mat33(*local_from_lidar[:3, :3].astype(np.float32).ravel()),
            wp.vec3(*local_from_lidar[:3, 3].astype(np.float32)),
            beam_dirs,
            float(max_range),
            float(range_noise_std),
            int(seed),
        ],
        outputs=[points, valid],
        device=device,
    )
    return points.numpy()[valid.numpy().astype(bool)]
