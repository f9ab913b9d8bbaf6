"""On-disk dataset format (synthetic worlds; the nuScenes adapter yields the same records).

WorldStore reads it; it is one of the two mapping.data.source.DataStore implementations
(the other: mapping.data.nuscenes.store.NuScenesStore).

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

import hashlib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from mapping.data.io import DataError, atomic_write_json, config_hash, confined, read_array, read_json, safe_name
from mapping.data.provenance import Provenance, ProvenanceError
from mapping.data.records import Camera, Frame, Location, MapElement, Sample, Trip, VectorMap

FORMAT_VERSION = 1
LIDAR_GROUND_COLUMN = 4  # LIDAR/<frame>.npy: x y z intensity is_ground


def _field(d: dict, key: str, where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise DataError(f"{where}: missing field {key!r}")
    return d[key]


def _number(value: Any, kind: type, where: str) -> int | float:
    """value as an int (kind int: a whole number) or a finite float; DataError naming `where` otherwise."""
    ok = not isinstance(value, bool) and isinstance(value, (int, float)) and np.isfinite(value)
    if kind is int and ok:
        ok = float(value).is_integer()
    if not ok:
        want = "a whole number" if kind is int else "a finite number"
        raise DataError(f"{where}: expected {want}, got {value!r}")
    return kind(value)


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
        try:
            pts = np.asarray(_field(item, "points", w), dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise DataError(f"{w}.points: not a numeric (N, 2) array ({e})") from e
        try:
            out.append(MapElement(_number(_field(item, "cls", w), int, f"{w}.cls"), pts))
        except ValueError as e:
            raise DataError(f"{w}: {e}") from e
    return VectorMap(tuple(out))


def camera_to_json(cam: Camera) -> dict:
    return {"name": cam.name, "intrinsics": cam.intrinsics, "cam_to_ego": cam.cam_to_ego, "width": cam.width, "height": cam.height}


def camera_from_json(d: dict, where: str) -> Camera:
    name = safe_name(str(_field(d, "name", where)), f"{where}.name")
    w = f"{where}[{name}]"
    try:
        return Camera(
            name=name,
            intrinsics=_matrix(_field(d, "intrinsics", w), (3, 3), f"{w}.intrinsics"),
            cam_to_ego=_matrix(_field(d, "cam_to_ego", w), (4, 4), f"{w}.cam_to_ego"),
            width=_number(_field(d, "width", w), int, f"{w}.width"),
            height=_number(_field(d, "height", w), int, f"{w}.height"),
        )
    except DataError:
        raise
    except ValueError as e:  # the record's own checks (positive size, ...)
        raise DataError(f"{w}: {e}") from e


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


def _ref(ref: Any, prefix: str, where: str) -> str:
    """A trip-folder reference as one relative to the world folder; it must stay inside the trip folder."""
    return f"{prefix}/{confined(prefix, ref, where).relative_to(prefix).as_posix()}"


def _prefixed(refs: Any, prefix: str, where: str) -> dict[str, str]:
    if not isinstance(refs, dict):
        raise DataError(f"{where}: expected an object of camera name -> file, got {type(refs).__name__}")
    return {str(k): _ref(v, prefix, f"{where}[{k}]") for k, v in refs.items()}


def frame_from_json(d: dict, where: str, prefix: str) -> Frame:
    token = safe_name(str(_field(d, "token", where)), f"{where}.token")
    w = f"{where}[{token}]"
    true = d.get("ego_to_world_true")
    lidar = d.get("lidar")
    lidar_to_ego = d.get("lidar_to_ego")
    sensor_poses = d.get("sensor_poses", {})
    if not isinstance(sensor_poses, dict):
        raise DataError(f"{w}.sensor_poses: expected an object of sensor name -> 4x4 pose")
    return Frame(
        token=token,
        timestamp=_number(_field(d, "timestamp", w), float, f"{w}.timestamp"),
        ego_to_world=_matrix(_field(d, "ego_to_world", w), (4, 4), f"{w}.ego_to_world"),
        images=_prefixed(_field(d, "images", w), prefix, f"{w}.images"),
        labels=_prefixed(d.get("labels", {}), prefix, f"{w}.labels"),
        depths=_prefixed(d.get("depths", {}), prefix, f"{w}.depths"),
        lidar=_ref(lidar, prefix, f"{w}.lidar") if lidar else None,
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
    token = safe_name(str(_field(d, "token", where)), f"{where}: token")
    location = safe_name(str(_field(d, "location", where)), f"{where}: location")
    return Trip(token, location, cams, frames, str(d.get("time_of_day", "day")))


@dataclass(frozen=True)
class WorldStore:
    """Read access to a complete world folder (worlds/<name>-<hash>)."""

    root: Path

    @staticmethod
    def open(root: str | Path) -> "WorldStore":
        """The world in `root`; a simulated world's folder name, recorded hash and config must agree."""
        root = Path(root)
        path = root / "world.json"
        meta = read_json(path)
        if not isinstance(meta, dict) or meta.get("version") != FORMAT_VERSION:
            got = meta.get("version") if isinstance(meta, dict) else type(meta).__name__
            raise DataError(f"{path}: unsupported format version {got!r}")
        if "hash" in meta and "config" in meta:  # written by mapping.data.simulate: its name is its config's hash
            recorded = str(meta["hash"])
            computed = config_hash({"sim_version": meta.get("sim_version"), "world": meta["config"]})
            if computed != recorded:
                raise DataError(f"{path}: field 'config' hashes to {computed}, field 'hash' says {recorded} (edited?)")
            if root.name.rsplit("-", 1)[-1] != recorded:
                raise ProvenanceError(f"{root}: the folder name says world hash {root.name.rsplit('-', 1)[-1]}, its "
                                      f"world.json records {recorded} (renamed or copied under another world's name?)")
        return WorldStore(root)

    @cached_property
    def provenance(self) -> Provenance:
        """The world's identity: its config hash (world.json 'hash'); for a world written without one (by hand, in
        tests) a hash of world.json and of every trip's trip.json and gt.json."""
        meta = self.meta
        if meta.get("hash"):
            return Provenance("world", self.name, str(meta["hash"]))
        h = hashlib.sha256((self.root / "world.json").read_bytes())
        for loc in self.locations():
            for token in loc.trips:
                for name in ("trip.json", "gt.json"):
                    path = self.root / loc.name / token / name
                    h.update(path.read_bytes() if path.is_file() else b"")
        return Provenance("world", self.name, h.hexdigest()[:12])

    @property
    def meta(self) -> dict:
        return read_json(self.root / "world.json")

    def locations(self) -> tuple[Location, ...]:
        out = []
        for i, loc in enumerate(_field(self.meta, "locations", str(self.root / "world.json"))):
            where = f"{self.root / 'world.json'}: locations[{i}]"
            name = safe_name(str(_field(loc, "name", where)), f"{where}.name")
            trips = _field(loc, "trips", where)
            if not isinstance(trips, list):
                raise DataError(f"{where}.trips: expected a list of trip tokens, got {type(trips).__name__}")
            trips = tuple(safe_name(str(t), f"{where}.trips") for t in trips)
            out.append(Location(name, self.map_world(name), trips, str(loc.get("split", "train"))))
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
        """The file a record's reference names, which must lie inside the world folder."""
        return confined(self.root, ref, f"{self.root}: reference")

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
