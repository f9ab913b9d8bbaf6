"""A tiny analytic street for segmenter tests: true labels, depth and poses by ray casting a flat ground.

World frame (metres, z up): a road along x, carriageway |y| < 3.5 with a dashed centre line
(0.15 m wide, 3 m dashes every 6 m), a zebra crossing (x in [10, 13], 0.5 m stripes every
1 m across |y| < 3.2), a stop line (x in [14, 14.4], -3.5 < y < 0); curbs 3.5 < |y| < 3.75,
sidewalks to |y| = 6, terrain beyond; a driveway (x in [20, 24], 3.75 < y < 9) on the left.
A camera 1.5 m above the ground looks along +x, pitched 12 deg down; above the horizon is sky
(depth 0). Pixel centres at index + 0.5, OpenCV camera frame (mapping.conventions).
"""

from __future__ import annotations

import numpy as np

from mapping.semantics.segmenters import SegmentRequest
from mapping.semantics.taxonomy import fine_id

W, H = 240, 96
K = np.array([[120.0, 0.0, W / 2], [0.0, 120.0, 30.0], [0.0, 0.0, 1.0]])
ROAD, DASHED, ZEBRA, STOP = (fine_id("construction--flat--road"), fine_id("marking--continuous--dashed"),
                             fine_id("marking--discrete--crosswalk-zebra"), fine_id("marking--discrete--stop-line"))
CURB, SIDEWALK, TERRAIN, DRIVEWAY, SKY = (fine_id("construction--barrier--curb"), fine_id("sidewalk"),
                                          fine_id("nature--terrain"), fine_id("driveway"), fine_id("nature--sky"))


def world_label(xy: np.ndarray) -> np.ndarray:
    """Fine ids of world points (..., 2)."""
    x, y = xy[..., 0], xy[..., 1]
    ay = np.abs(y)
    out = np.full(x.shape, TERRAIN, np.uint8)
    out[ay < 6.0] = SIDEWALK
    out[ay < 3.75] = CURB
    out[(x >= 20) & (x <= 24) & (y > 3.75) & (y < 9.0)] = DRIVEWAY
    out[ay < 3.5] = ROAD
    out[(ay < 0.075) & (np.mod(x, 6.0) < 3.0)] = DASHED
    out[(x >= 10) & (x <= 13) & (ay < 3.2) & (np.mod(y + 3.2, 1.0) < 0.5)] = ZEBRA
    out[(x >= 14) & (x <= 14.4) & (y > -3.5) & (y < 0)] = STOP
    return out


def cam_to_world(x0: float, y0: float = 0.0, pitch_deg: float = 12.0, yaw_deg: float = 0.0) -> np.ndarray:
    p, a = np.deg2rad(pitch_deg), np.deg2rad(yaw_deg)
    f = np.array([np.cos(a) * np.cos(p), np.sin(a) * np.cos(p), -np.sin(p)])
    r = np.array([np.sin(a), -np.cos(a), 0.0])
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = r, np.cross(f, r), f, (x0, y0, 1.5)
    return m


def view(x0: float, y0: float = 0.0, key: str | None = None, rgb_level: int = 128, night: bool = False,
         yaw_deg: float = 0.0) -> SegmentRequest:
    """The request of a camera at (x0, y0): true labels, z-depth, K, pose; a uniform grey image."""
    pose = cam_to_world(x0, y0, yaw_deg=yaw_deg)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # camera frame, z = 1
    d = rays @ pose[:3, :3].T
    t = np.where(d[..., 2] < -1e-6, -pose[2, 3] / np.minimum(d[..., 2], -1e-6), np.inf)
    hit = np.isfinite(t) & (t < 200.0)
    xy = pose[:2, 3] + d[..., :2] * np.where(hit, t, 0.0)[..., None]
    label = np.where(hit, world_label(xy), SKY).astype(np.uint8)
    depth = np.where(hit, t, 0.0).astype(np.float32)  # rays have camera z = 1, so t is the z-depth
    rgb = np.full((H, W, 3), rgb_level, np.uint8)
    return SegmentRequest(rgb=rgb, key=key or f"x{x0:g}y{y0:g}/CAM_FRONT", true_label=label, depth=depth,
                          night=night, intrinsics=K, cam_to_world=pose, location="street")
