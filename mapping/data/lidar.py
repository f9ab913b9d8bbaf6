"""LiDAR files of either source as ego-frame points.

- `.npy` (synthetic worlds, mapping.data.store): (P, 5) float32 x, y, z, intensity,
  is_ground, already in the ego frame.
- `.bin` / `.pcd.bin` (nuScenes): float32 rows of x, y, z, intensity, ring index in the
  LiDAR sensor frame; Frame.lidar_to_ego moves them into the ego frame.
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
