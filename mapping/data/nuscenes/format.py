"""What the nuScenes format fixes, shared by the adapter and the exporter (no devkit needed).

Conventions of nuScenes (and so of every function here):
- translations in metres, rotations as unit quaternions (w, x, y, z) mapping the
  sensor (or ego) frame into the ego (or global) frame;
- ego frame: x forward, y left, z up, origin at the rear axle (on the ground);
- camera frame: x right, y down, z forward (OpenCV), so a calibrated camera's pose is
  directly this project's Camera.cam_to_ego;
- LIDAR_TOP frame: x right, y forward, z up; `.pcd.bin` files hold float32 rows of
  (x, y, z, intensity, ring index) in that frame;
- timestamps are integer microseconds.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import numpy as np

from mapping.data.io import DataError

CAMERAS: tuple[str, ...] = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
LIDAR = "LIDAR_TOP"
# NuScenesMap accepts only these map names (nuscenes.map_expansion.map_api.locations).
MAP_NAMES: tuple[str, ...] = ("boston-seaport", "singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown")
TABLES: tuple[str, ...] = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log", "scene",
    "sample", "sample_data", "sample_annotation", "map",
)  # fmt: skip
MAP_LAYERS_POLYGON: tuple[str, ...] = (
    "drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway", "stop_line", "carpark_area",
)  # fmt: skip
MAP_LAYERS_LINE: tuple[str, ...] = ("road_divider", "lane_divider", "traffic_light")
MAP_VERSION = "1.3"
MAP_MASK_RESOLUTION = 0.1  # m/px of the semantic prior PNG (the devkit's default)
US = 1e-6  # seconds per timestamp unit


def token(*parts: object) -> str:
    """A stable 32-hex-digit token (nuScenes tokens are 32 hex digits) from its parts."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def quat_to_matrix(q) -> np.ndarray:
    """(w, x, y, z) -> (3, 3) rotation; the quaternion is normalised first."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or not np.linalg.norm(q) > 0:
        raise ValueError(f"quaternion must be 4 finite numbers (w, x, y, z), got {q}")
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (w, x, y, z) with w >= 0 (Shepperd's method: stable for every rotation)."""
    m = np.asarray(r, dtype=np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"rotation must be (3, 3), got {m.shape}")
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = np.empty(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def pose_matrix(translation, rotation) -> np.ndarray:
    """nuScenes (translation [x, y, z], rotation [w, x, y, z]) -> (4, 4) source_to_target."""
    t = np.asarray(translation, dtype=np.float64)
    if t.shape != (3,):
        raise ValueError(f"translation must be [x, y, z], got {translation}")
    out = np.eye(4)
    out[:3, :3] = quat_to_matrix(rotation)
    out[:3, 3] = t
    return out


def pose_record(pose: np.ndarray) -> dict[str, list[float]]:
    """(4, 4) rigid pose -> {'translation': [x, y, z], 'rotation': [w, x, y, z]}."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"pose must be (4, 4), got {pose.shape}")
    return {"translation": pose[:3, 3].tolist(), "rotation": matrix_to_quat(pose[:3, :3]).tolist()}


_SCENE_LINE = re.compile(r"^[^\s#]+$")


def read_scene_list(path: str | Path) -> tuple[str, ...]:
    """Scene names from a text file: one per line; blank lines and '#' comments ignored."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: scene list not found")
    names = []
    for i, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if not _SCENE_LINE.match(line):
            raise DataError(f"{path}:{i}: expected one scene name per line, got {raw!r}")
        names.append(line)
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise DataError(f"{path}: scenes listed more than once: {dup[:5]}")
    return tuple(names)
