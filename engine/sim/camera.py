"""Pinhole cameras by ray casting: RGB, fine labels and depth in one warp launch.

Conventions: OpenCV camera frame (x right, y down, z forward); intrinsics K map camera
coordinates to pixels with pixel centres at integer + 0.5, so pixel (row y, col x)
casts one ray through K^-1 (x + 0.5, y + 0.5, 1). Depth is metres along the optical
axis (camera z) of the nearest hit, 0 where the ray hit nothing (sky). Arrays are
(C, H, W[, 3]) in the order the cameras were given. Shading: engine.sim.shading.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from engine.sim.raycast import (
    HIT_NONE,
    GroundRasters,
    ObjectTable,
    SceneIds,
    surface_of,
    trace_any,
    trace_closest,
)
from engine.sim.shading import ShadeParams, irradiance, sky_colour, to_uint8, tone_map

# Rendering is not differentiated: skip adjoint code generation (faster compiles).
wp.set_module_options({"enable_backward": False})

CAMERA_MAX_RANGE = wp.constant(1.0e4)  # metres; beyond any location
SHADOW_BIAS = wp.constant(2.0e-3)  # metres off the surface: far above float32 error in the local frame


@dataclass(frozen=True)
class CameraFrame:
    """What C cameras saw at one instant."""

    rgb: np.ndarray  # (C, H, W, 3) uint8
    label: np.ndarray  # (C, H, W) uint8 fine label ids; sky where nothing was hit
    depth: np.ndarray  # (C, H, W) float32 metres along the optical axis, 0 = nothing hit


@wp.kernel
def render_cameras_kernel(
    ids: SceneIds,
    ground: GroundRasters,
    statics: ObjectTable,
    dynamics: ObjectTable,
    rot: wp.array(dtype=wp.mat33),  # local_from_cam rotation
    pos: wp.array(dtype=wp.vec3),  # camera centre, local frame
    k_inv: wp.array(dtype=wp.mat33),
    sp: ShadeParams,
    seed: int,
    rgb: wp.array4d(dtype=wp.uint8),
    label: wp.array3d(dtype=wp.uint8),
    depth: wp.array3d(dtype=wp.float32),
):
    c, y, x = wp.tid()
    ray_cam = wp.normalize(k_inv[c] @ wp.vec3(float(x) + 0.5, float(y) + 0.5, 1.0))
    d = rot[c] @ ray_cam
    o = pos[c]
    hit = trace_closest(ids, o, d, CAMERA_MAX_RANGE)

    colour = wp.vec3(0.0)
    if hit.kind == HIT_NONE:
        colour = sky_colour(sp, d)
        label[c, y, x] = wp.uint8(sp.sky_label)
        depth[c, y, x] = 0.0
    else:
        p = o + d * hit.t
        surf = surface_of(hit, p, ground, statics, dynamics)
        visible = float(1.0)
        if sp.shadows != 0 and sp.sun_intensity > 0.0 and wp.dot(hit.normal, sp.sun_dir) > 0.0:
            start = p + hit.normal * (SHADOW_BIAS + 1.0e-5 * hit.t)
            if trace_any(ids, start, sp.sun_dir, CAMERA_MAX_RANGE):
                visible = 0.0
        e = irradiance(sp, p, hit.normal, visible)
        colour = tone_map(sp, surf.albedo * e)
        label[c, y, x] = wp.uint8(surf.label)
        depth[c, y, x] = hit.t * ray_cam[2]

    if sp.noise_std > 0.0:
        state = wp.rand_init(seed, (c * rgb.shape[1] + y) * rgb.shape[2] + x)
        colour = colour + sp.noise_std * wp.vec3(wp.randn(state), wp.randn(state), wp.randn(state))
    rgb[c, y, x, 0] = to_uint8(colour[0])
    rgb[c, y, x, 1] = to_uint8(colour[1])
    rgb[c, y, x, 2] = to_uint8(colour[2])


def check_cameras(world_from_cams: np.ndarray, intrinsics: np.ndarray, width: int, height: int) -> None:
    """ValueError naming the argument unless the camera batch is well formed."""
    if world_from_cams.ndim != 3 or world_from_cams.shape[1:] != (4, 4):
        raise ValueError(f"world_from_cams must be (C, 4, 4), got {world_from_cams.shape}")
    c = world_from_cams.shape[0]
    if intrinsics.shape != (c, 3, 3):
        raise ValueError(f"intrinsics must be ({c}, 3, 3) to match world_from_cams, got {intrinsics.shape}")
    if c == 0:
        raise ValueError("world_from_cams must hold at least one camera, got 0")
    ints = isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer))
    if not (ints and width > 0 and height > 0):
        raise ValueError(f"width and height must be positive ints, got {width!r} x {height!r}")
    rot = world_from_cams[:, :3, :3]
    err = np.abs(np.einsum("cji,cjk->cik", rot, rot) - np.eye(3)).max()
    if not np.isfinite(err) or err > 1e-4:
        raise ValueError(f"world_from_cams rotations must be orthonormal, max |R^T R - I| = {err:.3g}")
    if not np.all(np.isfinite(intrinsics)) or np.any(np.abs(np.linalg.det(intrinsics)) < 1e-12):
        raise ValueError("intrinsics must be finite and invertible")


def launch_cameras(
    ids: SceneIds,
    ground: GroundRasters,
    statics: ObjectTable,
    dynamics: ObjectTable,
    local_from_cams: np.ndarray,
    intrinsics: np.ndarray,
    width: int,
    height: int,
    sp: ShadeParams,
    seed: int,
    device,
) -> CameraFrame:
    """Render every camera in one launch of (C, H, W) threads and copy the images back."""
    c = local_from_cams.shape[0]
    rot = wp.array(local_from_cams[:, :3, :3].astype(np.float32), dtype=wp.mat33, device=device)
    pos = wp.array(local_from_cams[:, :3, 3].astype(np.float32), dtype=wp.vec3, device=device)
    k_inv = wp.array(np.linalg.inv(intrinsics.astype(np.float64)).astype(np.float32), dtype=wp.mat33, device=device)
    rgb = wp.empty((c, height, width, 3), dtype=wp.uint8, device=device)
    label = wp.empty((c, height, width), dtype=wp.uint8, device=device)
    depth = wp.empty((c, height, width), dtype=wp.float32, device=device)
    wp.launch(
        render_cameras_kernel,
        dim=(c, height, width),
        inputs=[ids, ground, statics, dynamics, rot, pos, k_inv, sp, int(seed)],
        outputs=[rgb, label, depth],
        device=device,
    )
    return CameraFrame(rgb=rgb.numpy(), label=label.numpy(), depth=depth.numpy())
