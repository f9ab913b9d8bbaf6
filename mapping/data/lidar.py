"""LiDAR files of either source as ego-frame points.

- `.npy` (synthetic worlds, mapping.data.store): (P, 5) float32 x, y, z, intensity,
  is_ground, already in the ego frame.
- `.bin` / `.pcd.bin` (nuScenes): float32 rows of x, y, z, intensity, ring index in the
  LiDAR sensor frame; Frame.lidar_to_ego moves them into the ego frame.

Data without a ground flag (nuScenes) gets one from `ground_mask`: a plane fitted by
RANSAC to the returns near the ego's ground (ego frame z = 0 at the wheels' contact,
within a height band and a horizontal range), then every return within a small distance
of that plane. One plane per sweep: on roads that bend vertically within the range
(crests, dips) the far returns drop out rather than come in wrong.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapping.data.io import DataError, read_array
from mapping.data.records import Frame

NUSCENES_POINT_DIMS = 5


def read_lidar(path: str | Path, lidar_to_ego: np.ndarray | None = None) -> np.ndarray:
    """(P, C) float32 points; columns 0-2 in the ego frame, the others as stored."""
    path = Path(path)
    if path.suffix == ".npy":
        pts = read_array(path, ndim=2)
    elif path.suffix == ".bin":
        if not path.is_file():
            raise DataError(f"{path}: LiDAR file not found")
        raw = np.fromfile(path, dtype=np.float32)
        if raw.size % NUSCENES_POINT_DIMS:
            raise DataError(f"{path}: {raw.size} float32 values are not rows of {NUSCENES_POINT_DIMS} (x, y, z, intensity, ring)")
        pts = raw.reshape(-1, NUSCENES_POINT_DIMS)
    else:
        raise DataError(f"{path}: unknown LiDAR file type {path.suffix!r} (expected .npy or .pcd.bin)")
    if pts.shape[1] < 3:
        raise DataError(f"{path}: LiDAR points need at least x, y, z columns, got shape {pts.shape}")
    pts = pts.astype(np.float32, copy=True)
    if lidar_to_ego is not None:
        t = np.asarray(lidar_to_ego, dtype=np.float64)
        if t.shape != (4, 4):
            raise ValueError(f"lidar_to_ego must be (4, 4), got {t.shape}")
        pts[:, :3] = (pts[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]).astype(np.float32)
    return pts


def read_frame_lidar(root: str | Path, frame: Frame) -> np.ndarray:
    """The frame's LiDAR points in its ego frame; root is the folder its paths are relative to."""
    if frame.lidar is None:
        raise DataError(f"frame {frame.token} has no LiDAR")
    return read_lidar(Path(root) / frame.lidar, frame.lidar_to_ego)


def ground_mask(points: np.ndarray, ground_z: float = 0.0, band: float = 0.5, max_range: float = 30.0,
                inlier: float = 0.15, max_tilt_deg: float = 10.0, iterations: int = 64, seed: int = 0) -> np.ndarray:
    """(P,) bool: the ego-frame points (P, >=3) that lie on the ground plane of the sweep.

    Candidates: |z - ground_z| < band and horizontal distance to the ego origin < max_range.
    RANSAC (`iterations` triples of candidates, seeded: the same scan gives the same mask)
    keeps the plane tilted at most max_tilt_deg with the most candidates within `inlier`;
    a least-squares refit on those gives z = a x + b y + c, and a point is ground when it is
    within max_range and |z - (a x + b y + c)| < inlier. No plane (under 3 candidates): none.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (P, >=3) ego-frame x y z, got {pts.shape}")
    for name, v in (("band", band), ("max_range", max_range), ("inlier", inlier), ("iterations", iterations)):
        if not v > 0:
            raise ValueError(f"{name} must be > 0, got {v}")
    xyz = pts[:, :3]
    near = np.hypot(xyz[:, 0], xyz[:, 1]) < max_range
    cand = xyz[near & (np.abs(xyz[:, 2] - ground_z) < band)]
    if len(cand) < 3:
        return np.zeros(len(pts), bool)
    rng = np.random.default_rng(seed)
    triples = np.stack([rng.choice(len(cand), 3, replace=False) for _ in range(iterations)])
    a, b, c = cand[triples[:, 0]], cand[triples[:, 1]], cand[triples[:, 2]]
    normal = np.cross(b - a, c - a)
    length = np.linalg.norm(normal, axis=1)
    ok = (length > 1e-9) & (np.abs(normal[:, 2]) >= np.cos(np.radians(max_tilt_deg)) * np.maximum(length, 1e-12))
    if not ok.any():
        return np.zeros(len(pts), bool)
    normal, a = normal[ok] / length[ok, None], a[ok]
    votes = (np.abs((cand[None] - a[:, None]) @ normal[..., None])[..., 0] < inlier).sum(1)
    best = int(np.argmax(votes))
    on = np.abs((cand - a[best]) @ normal[best]) < inlier
    design = np.c_[cand[on, 0], cand[on, 1], np.ones(int(on.sum()))]
    coef = np.linalg.lstsq(design, cand[on, 2], rcond=None)[0]
    plane_z = xyz[:, 0] * coef[0] + xyz[:, 1] * coef[1] + coef[2]
    return near & (np.abs(xyz[:, 2] - plane_z) < inlier)
