"""The sensor rig on the ego vehicle: six nuScenes-like cameras and a spinning LiDAR.

Ego frame x forward, y left, z up, origin on the ground below the rear axle. Cameras
use the OpenCV frame (x right, y down, z forward); cam_to_ego maps camera to ego
coordinates. A mount's yaw turns the optical axis counter-clockwise from ego x, pitch
tilts it down. Intrinsics are those of the stored (cropped) image: the uncropped
image has height image_height / (1 - crop_top_fraction), cy = principal_y_fraction
of it, and the top crop_top_fraction rows (sky) are cut, which shifts cy up. Pixel
centres at integer + 0.5 (cx = width / 2 is the image centre). Square pixels.

LiDAR: beams evenly spaced in elevation, azimuth steps evenly spaced over a revolution
starting at the sensor's x axis, counter-clockwise (engine.sim.lidar's beam pattern and
ray order). The sensor frame is the ego frame translated to the mount.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from engine.sim.lidar import beam_directions
from mapping.data.records import Camera
from mapping.data.synthetic.config import CameraMount, RigConfig, WorldConfig


def _rig_cfg(cfg: WorldConfig | RigConfig) -> RigConfig:
    if isinstance(cfg, WorldConfig):
        return cfg.rig
    if isinstance(cfg, RigConfig):
        return cfg
    raise TypeError(f"cfg must be a WorldConfig or RigConfig, got {type(cfg).__name__}")


def cam_to_ego(mount: CameraMount) -> np.ndarray:
    """(4, 4) OpenCV camera -> ego for a mount."""
    yaw, pitch = np.deg2rad(mount.yaw), np.deg2rad(mount.pitch)
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(forward, right)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2] = right, down, forward
    t[:3, 3] = mount.position
    return t


def intrinsics(rig: RigConfig, mount: CameraMount) -> np.ndarray:
    w, h = rig.image_width, rig.image_height
    full_h = h / (1.0 - rig.crop_top_fraction)
    crop_rows = full_h - h
    fx = 0.5 * w / np.tan(np.deg2rad(mount.hfov) / 2)
    return np.array([[fx, 0.0, 0.5 * w], [0.0, fx, rig.principal_y_fraction * full_h - crop_rows], [0.0, 0.0, 1.0]])


def make_rig(cfg: WorldConfig | RigConfig) -> tuple[Camera, ...]:
    """The cameras of the rig, in config order (nuScenes names by default)."""
    rig = _rig_cfg(cfg)
    return tuple(
        Camera(m.name, intrinsics(rig, m), cam_to_ego(m), rig.image_width, rig.image_height) for m in rig.cameras
    )


@dataclass(frozen=True)
class LidarRig:
    """What engine.sim.simulator.SensorSimulator.render_lidar takes, plus the mount."""

    sensor_to_ego: np.ndarray  # (4, 4) LiDAR frame (ego axes, translated to the mount) -> ego
    elevations_deg: np.ndarray  # (B,) beam elevations, ascending
    azimuth_steps: int  # firings per revolution
    max_range: float  # m
    range_noise_std: float  # m

    @property
    def num_rays(self) -> int:
        return int(len(self.elevations_deg) * self.azimuth_steps)

    def directions(self) -> np.ndarray:
        """(A * B, 3) unit rays in the LiDAR frame, in the simulator's order (ray i = step * B + beam)."""
        return beam_directions(self.elevations_deg, self.azimuth_steps)


def make_lidar(cfg: WorldConfig | RigConfig) -> LidarRig:
    lc = _rig_cfg(cfg).lidar
    t = np.eye(4)
    t[:3, 3] = lc.position
    elev = np.linspace(lc.elevation[0], lc.elevation[1], lc.beams)
    return LidarRig(t, elev, int(lc.azimuth_steps), float(lc.max_range), float(lc.range_noise_std))
