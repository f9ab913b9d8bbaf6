"""nuScenes as this project's records, through nuscenes-devkit (an optional extra, imported lazily).

- A scene is a Trip (token = the scene name). Its frames follow the reference camera's
  sample_data chain (keyframes and sweeps, ~12 Hz; a sweep belongs to the scene of its
  nearest sample, the devkit's sample_token); every other camera contributes the
  image nearest in time (within max_camera_offset_s, each image used once) and the
  LiDAR the sweep nearest in time. A keyframe frame's token is its sample token and
  uses exactly the sample's sample_data.
- Frame.ego_to_world is the ego pose of the frame's LiDAR sample_data (the sample's
  pose on keyframes, the one MapTR's GT is built at); nuScenes sensors fire at different
  times, so Frame.sensor_poses holds each camera's own ego pose where it differs.
  Frame.lidar references the `.pcd.bin` file (sensor frame) and Frame.lidar_to_ego its
  calibration; mapping.data.lidar.read_lidar gives ego-frame points.
- Trip.cameras are the calibrated cameras (OpenCV frame = nuScenes camera frame), from
  the first keyframe; a scene whose calibration changes is rejected. Sample.cameras are
  the same cameras moved into the keyframe's ego frame (cam_to_ego composed with the ego
  motion between the image and the keyframe, as MapTR's sensor2lidar does).
- Timestamps are seconds since the trip's first frame. Paths are relative to dataroot.
- GT: mapping.data.nuscenes.maps.MapGeometry, in the planar ego frame of each keyframe
  (xy translation and yaw of ego_to_world, as the synthetic GT), clipped to the BEV range.
- Splits: scene-list text files (one scene name per line) named by config
  (train_scenes, val_scenes), e.g. the geographically disjoint split of Lilja et al.
  (CVPR 2024); with neither, the devkit's official split of the version (whose train
  and val overlap geographically). Scenes in
  no list belong to no split; names in a list but not in the dataset are skipped.
- Multi-trip groups: engine.recon.field.group_trips per map location and split.
- What label generation and training read is mapping.data.nuscenes.store.NuScenesStore,
  this adapter behind the DataStore protocol (its locations are these groups).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from engine.recon.field import group_trips
from mapping.conventions import BEV
from mapping.data.io import DataError, confined, safe_name
from mapping.data.nuscenes.format import CAMERAS, LIDAR, pose_matrix, read_scene_list
from mapping.data.nuscenes.maps import MapGeometry
from mapping.data.records import Camera, Frame, Sample, Trip, VectorMap
from mapping.data.synthetic.gt import planar_pose

log = logging.getLogger(__name__)
_NIGHT = re.compile(r"\bnight\b", re.IGNORECASE)


@dataclass(frozen=True)
class NuScenesConfig:
    """Hydra group `nuscenes`."""

    dataroot: str = "data/nuscenes"
    version: str = "v1.0-trainval"
    train_scenes: str = ""  # scene-list text file of the train split ('' with val_scenes '': the official split)
    val_scenes: str = ""  # ... of the val split
    cameras: tuple[str, ...] = CAMERAS
    reference_camera: str = "CAM_FRONT"  # its sample_data chain defines the frames
    lidar: str = LIDAR
    sweeps: bool = True  # False: keyframes only
    max_camera_offset_s: float = 0.06  # an image further in time from the reference is not part of a frame
    max_lidar_offset_s: float = 0.05
    group_distance_m: float = 20.0  # trips whose trajectories come this close form a multi-trip group
    group_max_trips: int = 50
    # LiDAR ground flag (mapping.data.lidar.ground_mask, NuScenesStore.ground_lidar): a RANSAC plane through the
    # returns within ground_band_m of the ego frame's z = 0 (the ground under the rear axle) and ground_range_m
    # of the ego, then every return within ground_inlier_m of that plane
    ground_band_m: float = 0.5
    ground_range_m: float = 30.0
    ground_inlier_m: float = 0.15

    def __post_init__(self) -> None:
        if isinstance(self.cameras, list):
            object.__setattr__(self, "cameras", tuple(self.cameras))
        if self.reference_camera not in self.cameras:
            raise ValueError(f"nuscenes.reference_camera {self.reference_camera!r} is not in nuscenes.cameras {self.cameras}")
        for name in ("max_camera_offset_s", "max_lidar_offset_s", "group_distance_m", "ground_band_m", "ground_range_m",
                     "ground_inlier_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"nuscenes.{name} must be > 0, got {getattr(self, name)}")
        if self.group_max_trips < 1:
            raise ValueError(f"nuscenes.group_max_trips must be >= 1, got {self.group_max_trips}")

    @property
    def split_files(self) -> dict[str, str]:
        return {k: v for k, v in (("train", self.train_scenes), ("val", self.val_scenes)) if v}


def open_nuscenes(dataroot: str | Path, version: str):
    """The devkit's NuScenes database (quiet), with a clear error when the extra is missing."""
    try:
        from nuscenes.nuscenes import NuScenes
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "nuscenes-devkit is not installed: pip install -e '.[nuscenes]' && pip install --no-deps nuscenes-devkit==1.2.0"
        ) from e
    root = Path(dataroot)
    if not (root / version).is_dir():
        raise DataError(f"{root / version}: no nuScenes tables of version {version!r} under dataroot {root}")
    return NuScenes(version=version, dataroot=str(root), verbose=False)


class NuScenesAdapter:
    """Read access to a nuScenes dataset as Trips, Samples, GT maps, splits and trip groups."""

    def __init__(self, cfg: NuScenesConfig, nusc=None):
        self.cfg = cfg
        self.nusc = open_nuscenes(cfg.dataroot, cfg.version) if nusc is None else nusc
        self.root = Path(self.nusc.dataroot)
        self._scenes = {s["name"]: s for s in self.nusc.scene}
        self._trips: dict[str, Trip] = {}
        self._maps: dict[str, MapGeometry] = {}

    # ------------------------------------------------------------------ splits

    @cached_property
    def _split_of(self) -> dict[str, str]:
        lists = {k: read_scene_list(v) for k, v in self.cfg.split_files.items()}
        if not lists:
            from nuscenes.utils.splits import create_splits_scenes

            official = create_splits_scenes(verbose=False)
            lists = {k: tuple(official[k]) for k in ("train", "val") if k in official}
        out: dict[str, str] = {}
        for split, names in lists.items():
            for n in names:
                if n in out:
                    raise DataError(f"scene {n!r} is listed in split {out[n]!r} and in split {split!r}")
                out[n] = split
        missing = {k: sum(n not in self._scenes for n in v) for k, v in lists.items()}
        if any(missing.values()):
            log.warning("scenes listed but not in %s: %s (skipped)", self.root / self.cfg.version, missing)
        return {n: s for n, s in out.items() if n in self._scenes}

    def split_of(self, scene: str) -> str | None:
        return self._split_of.get(scene)

    def scene_names(self, split: str | None = None) -> tuple[str, ...]:
        """Scene names of a split (all scenes of the dataset for None), in table order."""
        if split is None:
            return tuple(self._scenes)
        return tuple(n for n in self._scenes if self._split_of.get(n) == split)

    def location_of(self, scene: str) -> str:
        return self.nusc.get("log", self.scene(scene)["log_token"])["location"]

    def scene(self, name: str) -> dict:
        """The devkit's scene record of a scene name."""
        if name not in self._scenes:
            raise KeyError(f"no scene {name!r} in {self.root / self.cfg.version}")
        return self._scenes[name]

    # ------------------------------------------------------------------ trips

    def _pose(self, sd: dict) -> np.ndarray:
        ep = self.nusc.get("ego_pose", sd["ego_pose_token"])
        return pose_matrix(ep["translation"], ep["rotation"])

    def _calibration(self, sd: dict) -> dict:
        return self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])

    def _chain(self, sd_token: str, scene_token: str) -> list[dict]:
        """The sample_data of the chain through sd_token that belong to the scene (their nearest
        sample is the scene's), in time order."""
        first = self.nusc.get("sample_data", sd_token)
        back, cur = [], first
        while cur["prev"]:
            cur = self.nusc.get("sample_data", cur["prev"])
            back.append(cur)
        fwd, cur = [], first
        while cur["next"]:
            cur = self.nusc.get("sample_data", cur["next"])
            fwd.append(cur)
        chain = back[::-1] + [first] + fwd
        return [sd for sd in chain if self.nusc.get("sample", sd["sample_token"])["scene_token"] == scene_token]

    def _filename(self, sd: dict) -> str:
        """A sample_data's file, relative to the dataroot and inside it."""
        where = f"{self.root / self.cfg.version}: sample_data {sd['token']}"
        return confined(self.root, sd["filename"], where).relative_to(self.root).as_posix()

    def _camera(self, name: str, sd: dict) -> Camera:
        cs = self._calibration(sd)
        k = np.asarray(cs["camera_intrinsic"], dtype=np.float64)
        if k.shape != (3, 3):
            raise DataError(f"calibrated_sensor {cs['token']} of {name}: camera_intrinsic must be 3x3, got {k.shape}")
        return Camera(name, k, pose_matrix(cs["translation"], cs["rotation"]), int(sd["width"]), int(sd["height"]))

    def trip(self, name: str) -> Trip:
        """The scene `name` as a Trip (cached)."""
        if name not in self._trips:
            self._trips[name] = self._build_trip(self.scene(name))
        return self._trips[name]

    def trips(self, split: str | None = None) -> tuple[Trip, ...]:
        return tuple(self.trip(n) for n in self.scene_names(split))

    def _build_trip(self, scene: dict) -> Trip:
        c = self.cfg
        first = self.nusc.get("sample", scene["first_sample_token"])
        chains = {ch: self._chain(first["data"][ch], scene["token"]) for ch in (*c.cameras, c.lidar) if ch in first["data"]}
        missing = [ch for ch in (*c.cameras, c.lidar) if ch not in chains]
        if missing:
            raise DataError(f"scene {scene['name']}: first sample has no sample_data for {missing}")
        for ch, chain in chains.items():
            tokens = {sd["calibrated_sensor_token"] for sd in chain}
            if len(tokens) != 1:
                raise DataError(f"scene {scene['name']}: {ch} changes calibration within the scene ({len(tokens)} records)")
        cameras = tuple(self._camera(ch, self.nusc.get("sample_data", first["data"][ch])) for ch in c.cameras)
        lidar_cs = self._calibration(chains[c.lidar][0])
        lidar_to_ego = pose_matrix(lidar_cs["translation"], lidar_cs["rotation"])
        channels = {ch: _Channel(chain) for ch, chain in chains.items()}
        frames = []
        for ref in chains[c.reference_camera]:
            if not ref["is_key_frame"] and not c.sweeps:
                continue
            frames.append(self._frame(ref, self._frame_data(ref, channels), lidar_to_ego))
        frames.sort(key=lambda f: f[0])
        t0 = frames[0][0]
        out = tuple(
            Frame(f.token, (ts - t0) * 1e-6, f.ego_to_world, f.images, lidar=f.lidar, is_keyframe=f.is_keyframe,
                  sensor_poses=f.sensor_poses, lidar_to_ego=f.lidar_to_ego)
            for ts, f in frames
        )  # fmt: skip
        tod = "night" if _NIGHT.search(scene.get("description", "")) else "day"
        return Trip(safe_name(scene["name"], f"{self.root / self.cfg.version}: scene name"),
                    self.location_of(scene["name"]), cameras, out, tod)

    def _frame_data(self, ref: dict, channels: dict[str, "_Channel"]) -> dict[str, dict]:
        """sample_data of every channel for the frame of reference sample_data `ref`."""
        c = self.cfg
        if ref["is_key_frame"]:
            sample = self.nusc.get("sample", ref["sample_token"])
            return {ch: self.nusc.get("sample_data", sample["data"][ch]) for ch in channels if ch in sample["data"]}
        out = {c.reference_camera: ref}
        for ch, chan in channels.items():
            if ch != c.reference_camera:
                limit = c.max_lidar_offset_s if ch == c.lidar else c.max_camera_offset_s
                sd = chan.take_nearest(int(ref["timestamp"]), int(round(limit * 1e6)))
                if sd is not None:
                    out[ch] = sd
        return out

    def _frame(self, ref: dict, sds: dict[str, dict], lidar_to_ego: np.ndarray) -> tuple[int, Frame]:
        c = self.cfg
        lidar = sds.get(c.lidar)
        anchor = lidar if lidar is not None else ref
        pose = self._pose(anchor)
        cams = [ch for ch in c.cameras if ch in sds]
        sensor_poses = {}
        for ch in cams:
            p = self._pose(sds[ch])
            if not np.array_equal(p, pose):
                sensor_poses[ch] = p
        token = ref["sample_token"] if ref["is_key_frame"] else ref["token"]
        frame = Frame(
            safe_name(token, f"sample_data {ref['token']}: token"), 0.0, pose,
            {ch: self._filename(sds[ch]) for ch in cams},
            lidar=None if lidar is None else self._filename(lidar), is_keyframe=bool(ref["is_key_frame"]),
            sensor_poses=sensor_poses, lidar_to_ego=None if lidar is None else lidar_to_ego,
        )  # fmt: skip
        return int(anchor["timestamp"]), frame

    # ------------------------------------------------------------------ maps and samples

    def map_geometry(self, location: str) -> MapGeometry:
        if location not in self._maps:
            from nuscenes.map_expansion.map_api import NuScenesMap

            path = self.root / "maps" / "expansion" / f"{location}.json"
            if not path.is_file():
                raise DataError(f"{path}: map expansion of {location!r} not found (download the nuScenes map expansion)")
            self._maps[location] = MapGeometry.from_map_api(NuScenesMap(dataroot=str(self.root), map_name=location))
        return self._maps[location]

    def gt_in_ego(self, location: str, ego_to_world: np.ndarray, grid=BEV) -> VectorMap:
        """GT in the planar ego frame of ego_to_world, clipped to grid's range (MapTR's rules)."""
        return self.map_geometry(location).elements(planar_pose(ego_to_world), grid)

    def keyframe_gt(self, scene: str) -> dict[str, VectorMap]:
        trip = self.trip(scene)
        return {f.token: self.gt_in_ego(trip.location, f.ego_to_world) for f in trip.keyframes}

    def samples(self, split: str | None = None) -> tuple[Sample, ...]:
        """Every keyframe of the split as a Sample with GT in its ego frame."""
        return tuple(keyframe_sample(trip, f, self.gt_in_ego(trip.location, f.ego_to_world))
                     for trip in self.trips(split) for f in trip.keyframes)

    def keyframe_positions(self, scene: str) -> np.ndarray:
        """(K, 3) world positions of the scene's samples (2 Hz: enough to find neighbouring trips,
        without building the trip)."""
        out, tok = [], self.scene(scene)["first_sample_token"]
        while tok:
            sample = self.nusc.get("sample", tok)
            out.append(self._pose(self.nusc.get("sample_data", sample["data"][self.cfg.lidar]))[:3, 3])
            tok = sample["next"]
        return np.stack(out)

    def trip_groups(self, split: str | None = None) -> list[list[str]]:
        """Multi-trip groups: scenes of one map location and split whose trajectories come within
        group_distance_m; scenes outside every split are left out."""
        scenes = [n for n in self.scene_names(split) if self.split_of(n) is not None]
        groups: list[list[str]] = []
        for loc in sorted({self.location_of(n) for n in scenes}):
            names = [n for n in scenes if self.location_of(n) == loc]
            traj = {n: self.keyframe_positions(n) for n in names}
            groups += group_trips(traj, {n: self.split_of(n) for n in names}, self.cfg.group_distance_m, self.cfg.group_max_trips)
        return groups

    def path(self, ref: str) -> Path:
        return confined(self.root, ref, f"{self.root}: filename")


def keyframe_sample(trip: Trip, frame: Frame, gt: VectorMap) -> Sample:
    """A keyframe as a Sample: its cameras moved into the keyframe's ego frame (each image's own ego pose,
    Frame.pose_of), the trip's location, GT `gt` (in the keyframe's ego frame)."""
    world_to_ego = np.linalg.inv(frame.ego_to_world)
    cams = tuple(
        Camera(cam.name, cam.intrinsics, world_to_ego @ frame.pose_of(cam.name) @ cam.cam_to_ego, cam.width, cam.height)
        for cam in trip.cameras if cam.name in frame.images
    )  # fmt: skip
    return Sample(frame.token, trip.token, trip.location, frame.timestamp, frame.ego_to_world, cams, frame.images, gt,
                  frame.lidar)


class _Channel:
    """One sensor's sample_data chain; sweeps are handed out once each, nearest in time first.
    Keyframe sample_data are never handed out: they belong to their samples' frames."""

    def __init__(self, chain: list[dict]):
        self.chain = chain
        self.ts = np.array([int(sd["timestamp"]) for sd in chain], dtype=np.int64)
        self.taken = np.array([bool(sd["is_key_frame"]) for sd in chain])

    def take_nearest(self, t: int, limit_us: int) -> dict | None:
        lo, hi = np.searchsorted(self.ts, t - limit_us, "left"), np.searchsorted(self.ts, t + limit_us, "right")
        free = [i for i in range(lo, hi) if not self.taken[i]]
        if not free:
            return None
        i = min(free, key=lambda k: abs(int(self.ts[k]) - t))
        self.taken[i] = True
        return self.chain[i]
