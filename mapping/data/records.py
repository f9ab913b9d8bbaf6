"""Records that cross module borders: frozen dataclasses holding numpy arrays.

Conventions (see mapping.conventions): poses are 4x4 float64 matrices mapping the
named source frame to the target frame; cameras use the OpenCV frame; image and
file references are paths relative to the dataset root they were loaded from.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mapping.conventions import ELEMENT_CLASS_NAMES, POLYGON_CLASSES


def _check_matrix(name: str, value: np.ndarray, shape: tuple[int, ...]) -> None:
    if not isinstance(value, np.ndarray) or value.shape != shape:
        got = getattr(value, "shape", type(value).__name__)
        raise ValueError(f"{name} must be a numpy array of shape {shape}, got {got}")
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{name} contains non-finite values")


@dataclass(frozen=True)
class Camera:
    """A pinhole camera rigidly mounted on the ego vehicle."""

    name: str
    intrinsics: np.ndarray  # (3, 3) K, pixels, for the stored image size
    cam_to_ego: np.ndarray  # (4, 4) OpenCV camera frame -> ego frame
    width: int
    height: int

    def __post_init__(self) -> None:
        _check_matrix(f"Camera[{self.name}].intrinsics", self.intrinsics, (3, 3))
        _check_matrix(f"Camera[{self.name}].cam_to_ego", self.cam_to_ego, (4, 4))
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"Camera[{self.name}] image size must be positive, got {self.width}x{self.height}")


@dataclass(frozen=True)
class Frame:
    """One timestamp of a trip: ego pose and per-camera image references.

    ego_to_world is the pose a pipeline sees (for synthetic multi-trip data it carries
    the trip's alignment error); ego_to_world_true is the pose the sensors were
    rendered with, when known.
    """

    token: str
    timestamp: float  # seconds since the trip start
    ego_to_world: np.ndarray  # (4, 4)
    images: dict[str, str]  # camera name -> RGB image path
    labels: dict[str, str] = field(default_factory=dict)  # camera name -> fine label image path
    depths: dict[str, str] = field(default_factory=dict)  # camera name -> depth path
    lidar: str | None = None  # points: x, y, z, intensity, ... in the ego frame (or lidar_to_ego's sensor frame)
    is_keyframe: bool = False
    ego_to_world_true: np.ndarray | None = None  # (4, 4)
    # sensor name -> (4, 4) ego_to_world at that sensor's capture time, for data whose
    # sensors fire at different times (nuScenes: each image has its own ego pose); a
    # sensor not listed was captured at ego_to_world
    sensor_poses: dict[str, np.ndarray] = field(default_factory=dict)
    lidar_to_ego: np.ndarray | None = None  # (4, 4) when the lidar file holds sensor-frame points (nuScenes)

    def __post_init__(self) -> None:
        _check_matrix(f"Frame[{self.token}].ego_to_world", self.ego_to_world, (4, 4))
        if self.ego_to_world_true is not None:
            _check_matrix(f"Frame[{self.token}].ego_to_world_true", self.ego_to_world_true, (4, 4))
        for name, pose in self.sensor_poses.items():
            _check_matrix(f"Frame[{self.token}].sensor_poses[{name}]", pose, (4, 4))
        if self.lidar_to_ego is not None:
            _check_matrix(f"Frame[{self.token}].lidar_to_ego", self.lidar_to_ego, (4, 4))

    def pose_of(self, sensor: str) -> np.ndarray:
        """(4, 4) ego_to_world when `sensor` captured its data."""
        return self.sensor_poses.get(sensor, self.ego_to_world)


@dataclass(frozen=True)
class Trip:
    """A drive through one location with one camera rig."""

    token: str
    location: str
    cameras: tuple[Camera, ...]
    frames: tuple[Frame, ...]  # in time order; keyframes are flagged
    time_of_day: str = "day"

    @property
    def keyframes(self) -> tuple[Frame, ...]:
        return tuple(f for f in self.frames if f.is_keyframe)

    def camera(self, name: str) -> Camera:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"trip {self.token} has no camera {name!r}; cameras: {[c.name for c in self.cameras]}")

    def positions(self) -> np.ndarray:
        """(F, 3) ego positions in the world frame, as the pipeline sees them."""
        return np.stack([f.ego_to_world[:3, 3] for f in self.frames])


@dataclass(frozen=True)
class MapElement:
    """One vector map element: a polyline, or a closed polygon (first point == last)."""

    cls: int  # mapping.conventions.MapClass, or CENTERLINE_CLASS (3) for a lane centreline
    points: np.ndarray  # (N, 2) metres, float64

    def __post_init__(self) -> None:
        if not 0 <= int(self.cls) < len(ELEMENT_CLASS_NAMES):
            raise ValueError(f"MapElement.cls must be in [0, {len(ELEMENT_CLASS_NAMES)}), got {self.cls}")
        pts = self.points
        if not isinstance(pts, np.ndarray) or pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"MapElement.points must be an (N>=2, 2) array, got {getattr(pts, 'shape', pts)}")

    @property
    def is_polygon(self) -> bool:
        return int(self.cls) in POLYGON_CLASSES


@dataclass(frozen=True)
class VectorMap:
    """A set of map elements in one frame (world or an ego frame)."""

    elements: tuple[MapElement, ...]

    def of_class(self, cls: int) -> tuple[MapElement, ...]:
        return tuple(e for e in self.elements if int(e.cls) == int(cls))

    def transformed(self, target_from_source: np.ndarray) -> "VectorMap":
        """Apply a 4x4 (or 3x3 planar) rigid transform to every element's xy."""
        t = np.asarray(target_from_source, dtype=np.float64)
        if t.shape == (4, 4):
            rot, trans = t[:2, :2], t[:2, 3]
        elif t.shape == (3, 3):
            rot, trans = t[:2, :2], t[:2, 2]
        else:
            raise ValueError(f"transform must be 4x4 or 3x3, got {t.shape}")
        return VectorMap(tuple(MapElement(e.cls, e.points @ rot.T + trans) for e in self.elements))


@dataclass(frozen=True)
class Location:
    """A place with a known map (synthetic) or map expansion (nuScenes)."""

    name: str
    map_world: VectorMap
    trips: tuple[str, ...]  # trip tokens
    split: str = "train"  # train / val, geographically disjoint


@dataclass(frozen=True)
class Sample:
    """A keyframe sample as the online model sees it."""

    token: str  # the keyframe token
    trip: str
    location: str
    timestamp: float
    ego_to_world: np.ndarray  # (4, 4)
    cameras: tuple[Camera, ...]
    images: dict[str, str]
    map_ego: VectorMap  # GT in the keyframe's ego frame, clipped to the BEV range
    lidar: str | None = None
