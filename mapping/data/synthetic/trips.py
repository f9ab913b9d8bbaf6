"""Trips through a location: route, ego poses, time of day, alignment error and traffic.

Times in seconds from the trip start; frame i is at i * dt with dt = 1 / (keyframe_hz *
(sweeps_per_keyframe + 1)); every (sweeps_per_keyframe + 1)-th frame is a keyframe,
the first and last frames are keyframes. The ego drives its route (a chain of lane
centrelines and junction connectors) at constant speed with a slow lateral wander;
ego_to_world_true puts the ego origin on the ground below the rear axle (z from
ground_height_at, pitch / roll from the ground under the wheels).

Recorded poses carry the trip's alignment error, a rigid 2D transform about the
trip's mean position: ego_to_world = alignment @ ego_to_world_true, with per-axis
translation ~ N(0, alignment_translation_std^2) and yaw ~ N(0, alignment_yaw_std^2), plus a
height offset ~ N(0, alignment_z_std^2) drawn from its own stream (ALIGN_Z_STREAM), so that
setting it changes no other draw of the trip.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from engine.sim.scene import Lighting, TriangleMeshes
from mapping.data.synthetic.config import LightingConfig, TripsConfig, WorldConfig
from mapping.data.synthetic.curves import Curve
from mapping.data.synthetic.location import LocationScene, stream
from mapping.data.synthetic.meshes import merge_meshes
from mapping.data.synthetic.traffic import (
    EGO_CENTRE_X, EGO_LENGTH, EGO_TRACK, EGO_WHEELBASE, EGO_WIDTH, Traffic, ground_poses, place_vehicles,
    plan_traffic, random_route,
)  # fmt: skip

LEAD_ROOM = 45.0  # m of route planned beyond the trip's end, for a lead vehicle
TRIP_STREAM = 100  # trip k draws from stream(cfg, location, TRIP_STREAM + k)
PERMUTATION_STREAM = 99  # which (road, direction) each trip starts on
ALIGN_Z_STREAM = 10_000  # trip k's height offset draws from stream(cfg, location, ALIGN_Z_STREAM + k)


@dataclass(frozen=True)
class TripPlan:
    """Everything about one trip except the sensor data."""

    token: str
    location: str
    index: int
    time_of_day: str  # day / dusk / night
    lighting: Lighting
    speed: float  # m/s
    timestamps: np.ndarray  # (F,) s
    is_keyframe: np.ndarray  # (F,) bool
    ego_to_world_true: np.ndarray  # (F, 4, 4) the poses the sensors are rendered from
    ego_to_world: np.ndarray  # (F, 4, 4) recorded poses = alignment @ true
    alignment: np.ndarray  # (4, 4) recorded world <- true world
    route: Curve  # lane-centre path the ego follows (longer than driven, see LEAD_ROOM)
    route_lanes: tuple[int, ...]  # network lane ids along the route
    frame_lane: np.ndarray  # (F,) int lane id under the ego at each frame
    lateral_offset: np.ndarray  # (F,) m, ego offset to the left of its lane centre
    traffic: Traffic

    @property
    def num_frames(self) -> int:
        return int(len(self.timestamps))

    def frame_token(self, i: int) -> str:
        return f"{self.token}-f{i:04d}"

    @property
    def parked(self) -> TriangleMeshes:
        return self.traffic.parked

    def dynamic_meshes(self, frame_index: int) -> TriangleMeshes:
        """Moving vehicles at a frame, world frame (the ego is never among them)."""
        if not 0 <= frame_index < self.num_frames:
            raise ValueError(f"frame_index must be in [0, {self.num_frames}), got {frame_index}")
        return place_vehicles(self.traffic, frame_index)

    def meshes_at(self, location: LocationScene, frame_index: int) -> TriangleMeshes:
        """Everything opaque at a frame: the location's static objects, this trip's parked cars, moving vehicles."""
        return merge_meshes(location.objects, self.traffic.parked, self.dynamic_meshes(frame_index))


def make_lighting(lc: LightingConfig, rng: np.random.Generator) -> Lighting:
    elev = np.deg2rad(rng.uniform(*lc.sun_elevation))
    azim = rng.uniform(0.0, 2 * np.pi)
    sun = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    return Lighting(
        sun_direction=sun, sun_intensity=float(lc.sun_intensity), ambient=float(lc.ambient),
        sky_colour=np.array(lc.sky_colour, np.float32), headlights=float(lc.headlights),
        exposure=float(lc.exposure), noise_std=float(lc.noise_std), shadows=bool(lc.shadows),
    )  # fmt: skip


def frame_times(tc: TripsConfig) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (F,), is_keyframe (F,))."""
    per = tc.sweeps_per_keyframe + 1
    keyframes = max(int(round(tc.duration * tc.keyframe_hz)), 1) + 1
    n = (keyframes - 1) * per + 1
    return np.arange(n) / (tc.keyframe_hz * per), np.arange(n) % per == 0


def draw_alignment(tc: TripsConfig, centre: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) rigid planar error about `centre` (2,)."""
    d = rng.normal(0.0, tc.alignment_translation_std, size=2)
    theta = np.deg2rad(rng.normal(0.0, tc.alignment_yaw_std))
    c, s = np.cos(theta), np.sin(theta)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:2, 3] = centre + d - t[:2, :2] @ centre
    return t


def _wander(rng, amplitude: float):
    """Lateral offset as a function of route arc length: two slow waves, |offset| <= amplitude."""
    waves = [(rng.uniform(40.0, 90.0), rng.uniform(0, 2 * np.pi), 1.0), (rng.uniform(15.0, 35.0), rng.uniform(0, 2 * np.pi), 0.4)]
    return lambda q: amplitude * sum(a * np.sin(2 * np.pi * q / lam + ph) for lam, ph, a in waves) / 1.4


def ego_boxes(poses: np.ndarray) -> np.ndarray:
    """(F, 5) ego footprints from (F, 4, 4) poses."""
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    centre = poses[:, :2, 3] + EGO_CENTRE_X * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    return np.concatenate([centre, yaw[:, None], np.full((len(yaw), 2), [EGO_LENGTH, EGO_WIDTH])], 1)


def _pick_route(cfg: WorldConfig, location: LocationScene, rng, length: float, k: int) -> tuple:
    """A route of `length` m that stays inside the area shrunk by the border margin.

    Trip k first tries lanes of its own (road, direction), drawn from a location-level
    permutation, so trips of a location start on different roads and directions while
    each trip still depends only on (cfg, location, k).
    """
    net = location.network
    inner = shapely.box(*location.area).buffer(-cfg.trips.border_margin, join_style="mitre")
    if inner.is_empty:
        raise ValueError(f"world.trips.border_margin: {cfg.trips.border_margin} m leaves no room in world.locations.size")
    shapely.prepare(inner)
    real = [lane for lane in net.lanes if lane.road >= 0]
    pairs = sorted({(lane.road, lane.direction) for lane in real})
    mine = pairs[int(stream(cfg, location.index, PERMUTATION_STREAM).permutation(len(pairs))[k % len(pairs)])]
    preferred = [lane for lane in real if (lane.road, lane.direction) == mine]
    for attempt in range(400):
        pool = preferred if attempt < 100 else real
        lane = pool[int(rng.integers(len(pool)))]
        s0 = float(rng.uniform(0.0, lane.curve.length))
        walk = random_route(net, rng, lane.index, s0, length + LEAD_ROOM)
        if walk is None:
            walk = random_route(net, rng, lane.index, s0, length)
            if walk is None:
                continue
        ids, path, starts = walk
        driven = path.offset(0.0, 0.0, min(length, path.length), 1.0)
        if path.length >= length - 1e-6 and shapely.contains_xy(inner, driven[:, 0], driven[:, 1]).all():
            return ids, path, starts
    raise ValueError(
        f"world.trips.duration: no route of {length:.0f} m stays {cfg.trips.border_margin} m inside location "
        f"{location.name}; shorten the trips, lower world.trips.border_margin or enlarge world.locations.size"
    )


def plan_trip(cfg: WorldConfig, location: LocationScene, k: int) -> TripPlan:
    """Trip k of a location; depends only on (cfg, location, k)."""
    tc = cfg.trips
    rng = stream(cfg, location.index, TRIP_STREAM + k)
    times, keys = frame_times(tc)
    speed = float(rng.uniform(*tc.speed))
    ids, path, starts = _pick_route(cfg, location, rng, speed * float(times[-1]), k)
    s = speed * times
    wander = _wander(rng, tc.lateral_wander)
    offset = wander(s)
    xy = path.to_world(s, offset)
    d = path.to_world(s + 0.5, wander(s + 0.5)) - path.to_world(s - 0.5, wander(s - 0.5))
    yaw = np.arctan2(d[:, 1], d[:, 0])
    true = ground_poses(location.ground, xy, yaw, EGO_WHEELBASE, 0.0, EGO_TRACK)
    alignment = draw_alignment(tc, xy.mean(axis=0), rng)
    alignment[2, 3] = stream(cfg, location.index, ALIGN_Z_STREAM + k).normal(0.0, tc.alignment_z_std)
    time_of_day = tc.times_of_day[k % len(tc.times_of_day)]
    lighting = make_lighting(getattr(tc.lighting, time_of_day), rng)
    lane_idx = np.searchsorted(starts, s, side="right") - 1
    traffic = plan_traffic(cfg, location, ego_boxes(true), times, path, speed, rng)
    return TripPlan(
        token=f"{location.name}-trip{k:02d}", location=location.name, index=k, time_of_day=time_of_day,
        lighting=lighting, speed=speed, timestamps=times, is_keyframe=keys, ego_to_world_true=true,
        ego_to_world=alignment[None] @ true, alignment=alignment, route=path, route_lanes=ids,
        frame_lane=np.asarray(ids)[lane_idx], lateral_offset=offset, traffic=traffic,
    )  # fmt: skip


def plan_trips(cfg: WorldConfig, location: LocationScene) -> tuple[TripPlan, ...]:
    """The trips of a location (plan_trip for k = 0 .. per_location - 1)."""
    return tuple(plan_trip(cfg, location, k) for k in range(cfg.trips.per_location))
