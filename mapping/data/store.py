"""On-disk dataset format (synthetic worlds; the nuScenes adapter yields the same records).

WorldStore reads it; it is one of the two mapping.data.source.DataStore implementations
(the other: mapping.data.nuscenes_store.NuScenesStore).

Layout under a data root::

    worlds/<name>-<hash>/                 one world config; <hash> = config_hash(config)
        world.json                        written last: its presence marks the world complete
        <location>/map.json               world-frame GT vector map (+ lane centrelines)
        <location>/<trip>/trip.json       cameras, frames, poses, file references
        <location>/<trip>/gt.json         per keyframe: GT in its ego frame, clipped to the BEV range
        <location>/<trip>/<CAM>/<frame>.png          RGB uint8
        <location>/<trip>/<CAM>/<frame>_label.png    fine label ids uint8 (true labels)
        <location>/<trip>/<CAM>/<frame>_depth.png    uint16, metres * 256, 0 = sky
        <location>/<trip>/LIDAR/<frame>.npy          (P, 5) float32 x y z intensity is_ground, ego frame

A trip folder is built under a temporary name and renamed when complete, so an
interrupted simulation resumes at the first missing trip. Paths inside trip.json are
relative to the trip folder; records carry them relative to the world folder.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mapping.data.io import DataError, atomic_write_json, read_array, read_json
from mapping.data.records import Camera, Frame, Location, MapElement, Sample, Trip, VectorMap

FORMAT_VERSION = 1
LIDAR_GROUND_COLUMN = 4  # LIDAR/<frame>.npy: x y z intensity is_ground


def _field(d: dict, key: str, where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise DataError(f"{where}: missing field {key!r}")
    return d[key]


def _matrix(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise DataError(f"{where}: not a numeric array ({e})") from e
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise DataError(f"{where}: expected a finite {shape} array, got shape {arr.shape}")
    return arr


def vector_map_to_json(vmap: VectorMap) -> list[dict]:
    return [{"cls": int(e.cls), "points": np.asarray(e.points).round(5).tolist()} for e in vmap.elements]


def vector_map_from_json(items: Any, where: str) -> VectorMap:
    if not isinstance(items, list):
        raise DataError(f"{where}: expected a list of map elements, got {type(items).__name__}")
    out = []
    for i, item in enumerate(items):
        w = f"{where}[{i}]"
        pts = np.asarray(_field(item, "points", w), dtype=np.float64)
        try:
            out.append(MapElement(int(_field(item, "cls", w)), pts))
        except ValueError as e:
            raise DataError(f"{w}: {e}") from e
    return VectorMap(tuple(out))


def camera_to_json(cam: Camera) -> dict:
    return {"name": cam.name, "intrinsics": cam.intrinsics, "cam_to_ego": cam.cam_to_ego, "width": cam.width, "height": cam.height}


def camera_from_json(d: dict, where: str) -> Camera:
    name = str(_field(d, "name", where))
    w = f"{where}[{name}]"
    return Camera(
        name=name,
        intrinsics=_matrix(_field(d, "intrinsics", w), (3, 3), f"{w}.intrinsics"),
        cam_to_ego=_matrix(_field(d, "cam_to_ego", w), (4, 4), f"{w}.cam_to_ego"),
        width=int(_field(d, "width", w)),
        height=int(_field(d, "height", w)),
    )


def frame_to_json(frame: Frame) -> dict:
    d = {
        "token": frame.token,
        "timestamp": frame.timestamp,
        "is_keyframe": frame.is_keyframe,
        "ego_to_world": frame.ego_to_world,
        "images": frame.images,
        "labels": frame.labels,
        "depths": frame.depths,
        "lidar": frame.lidar,
    }
    if frame.ego_to_world_true is not None:
        d["ego_to_world_true"] = frame.ego_to_world_true
    if frame.sensor_poses:
        d["sensor_poses"] = frame.sensor_poses
    if frame.lidar_to_ego is not None:
        d["lidar_to_ego"] = frame.lidar_to_ego
    return d


def _prefixed(refs: dict, prefix: str) -> dict[str, str]:
    return {str(k): f"{prefix}/{v}" for k, v in refs.items()}


def frame_from_json(d: dict, where: str, prefix: str) -> Frame:
    token = str(_field(d, "token", where))
    w = f"{where}[{token}]"
    true = d.get("ego_to_world_true")
    lidar = d.get("lidar")
    lidar_to_ego = d.get("lidar_to_ego")
    sensor_poses = d.get("sensor_poses", {})
    if not isinstance(sensor_poses, dict):
        raise DataError(f"{w}.sensor_poses: expected an object of sensor name -> 4x4 pose")
    return Frame(
        token=token,
        timestamp=float(_field(d, "timestamp", w)),
        ego_to_world=_matrix(_field(d, "ego_to_world", w), (4, 4), f"{w}.ego_to_world"),
        images=_prefixed(_field(d, "images", w), prefix),
        labels=_prefixed(d.get("labels", {}), prefix),
        depths=_prefixed(d.get("depths", {}), prefix),
        lidar=f"{prefix}/{lidar}" if lidar else None,
        is_keyframe=bool(d.get("is_keyframe", False)),
        ego_to_world_true=None if true is None else _matrix(true, (4, 4), f"{w}.ego_to_world_true"),
        sensor_poses={str(k): _matrix(v, (4, 4), f"{w}.sensor_poses[{k}]") for k, v in sensor_poses.items()},
        lidar_to_ego=None if lidar_to_ego is None else _matrix(lidar_to_ego, (4, 4), f"{w}.lidar_to_ego"),
    )


def write_trip_json(trip_dir: Path, trip: Trip) -> None:
    """trip.json with file references relative to trip_dir."""
    atomic_write_json(
        trip_dir / "trip.json",
        {
            "version": FORMAT_VERSION,
            "token": trip.token,
            "location": trip.location,
            "time_of_day": trip.time_of_day,
            "cameras": [camera_to_json(c) for c in trip.cameras],
            "frames": [frame_to_json(f) for f in trip.frames],
        },
    )


def read_trip_json(path: Path, prefix: str) -> Trip:
    d = read_json(path)
    where = str(path)
    if d.get("version") != FORMAT_VERSION:
        raise DataError(f"{where}: unsupported format version {d.get('version')!r} (expected {FORMAT_VERSION})")
    cams = tuple(camera_from_json(c, f"{where}: cameras") for c in _field(d, "cameras", where))
    frames = tuple(frame_from_json(f, f"{where}: frames", prefix) for f in _field(d, "frames", where))
    if not frames:
        raise DataError(f"{where}: trip has no frames")
    return Trip(str(_field(d, "token", where)), str(_field(d, "location", where)), cams, frames, str(d.get("time_of_day", "day")))


@dataclass(frozen=True)
class WorldStore:
    """Read access to a complete world folder (worlds/<name>-<hash>)."""

    root: Path

    @staticmethod
    def open(root: str | Path) -> "WorldStore":
        root = Path(root)
        meta = read_json(root / "world.json")
        if meta.get("version") != FORMAT_VERSION:
            raise DataError(f"{root / 'world.json'}: unsupported format version {meta.get('version')!r}")
        return WorldStore(root)

    @property
    def meta(self) -> dict:
        return read_json(self.root / "world.json")

    def locations(self) -> tuple[Location, ...]:
        out = []
        for i, loc in enumerate(_field(self.meta, "locations", str(self.root / "world.json"))):
            where = f"{self.root / 'world.json'}: locations[{i}]"
            name = str(_field(loc, "name", where))
            out.append(Location(name, self.map_world(name), tuple(_field(loc, "trips", where)), str(loc.get("split", "train"))))
        return tuple(out)

    def map_world(self, location: str) -> VectorMap:
        path = self.root / location / "map.json"
        return vector_map_from_json(_field(read_json(path), "elements", str(path)), f"{path}: elements")

    def trip(self, location: str, token: str) -> Trip:
        return read_trip_json(self.root / location / token / "trip.json", prefix=f"{location}/{token}")

    def trips(self, split: str | None = None) -> tuple[Trip, ...]:
        return tuple(self.trip(loc.name, t) for loc in self.locations() if split in (None, loc.split) for t in loc.trips)

    def keyframe_gt(self, location: str, token: str) -> dict[str, VectorMap]:
        path = self.root / location / token / "gt.json"
        d = read_json(path)
        return {k: vector_map_from_json(v, f"{path}: {k}") for k, v in d.items()}

    def samples(self, split: str | None = None) -> tuple[Sample, ...]:
        """Every keyframe of the split as a Sample with GT in its ego frame."""
        out = []
        for loc in self.locations():
            if split not in (None, loc.split):
                continue
            for token in loc.trips:
                trip, gt = self.trip(loc.name, token), self.keyframe_gt(loc.name, token)
                for f in trip.keyframes:
                    if f.token not in gt:
                        raise DataError(f"{self.root / loc.name / token / 'gt.json'}: no GT for keyframe {f.token}")
                    out.append(Sample(f.token, trip.token, loc.name, f.timestamp, f.ego_to_world, trip.cameras, f.images, gt[f.token], f.lidar))
        return tuple(out)

    def path(self, ref: str) -> Path:
        return self.root / ref

    @property
    def name(self) -> str:
        """Names this world's caches (segmentations, reconstructions, labels): the folder name, <name>-<hash>."""
        return self.root.name

    def ground_lidar(self, frame: Frame) -> np.ndarray:
        """(Q, 3) float64 ego-frame LiDAR returns of the ground (the simulator's is_ground column)."""
        if frame.lidar is None:
            raise DataError(f"frame {frame.token} has no LiDAR")
        scan = read_array(self.path(frame.lidar), ndim=2)
        if scan.shape[1] <= LIDAR_GROUND_COLUMN:
            raise DataError(f"{self.path(frame.lidar)}: expected (P, 5) x y z intensity is_ground, got {scan.shape}")
        return scan[scan[:, LIDAR_GROUND_COLUMN] > 0.5, :3].astype(np.float64)
