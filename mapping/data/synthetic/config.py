"""WorldConfig: every parameter of the synthetic driving world (Hydra group ``world``).

Units: metres, seconds, degrees, percent where the field comment says so. A field
written as a pair ``(min, max)`` is a range: each location, road or object draws its
value uniformly from it (integers: inclusive). Everything is drawn from generators
seeded by ``(seed, location index, stream)``, so the same config gives the same world.

Validation happens once, when the root ``WorldConfig`` is built (``to_dataclass`` or
direct construction): a ``ValueError`` names the dotted field, e.g.
``world.roads.lane_width: must be in (2, 5) m, got [9, 9.5]``. Sub-configs built on
their own are only normalised (lists from OmegaConf become tuples).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any



def _p(default: Any, lo: float, hi: float, unit: str = "", closed: bool = True, kind: str = "scalar") -> Any:
    """A bounded field. kind: 'scalar'; 'range' a (min, max) pair inside the bounds; 'each' a tuple of bounded values."""
    meta = {"bounds": (lo, hi), "unit": unit, "closed": closed, "kind": kind}
    return field(default=default, metadata=meta)


def _r(default: tuple, lo: float, hi: float, unit: str = "", closed: bool = True) -> Any:
    return _p(default, lo, hi, unit, closed, kind="range")


class _Normalised:
    """OmegaConf hands lists for tuple fields; store tuples so configs stay hashable and frozen."""

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            if isinstance(v, list):
                object.__setattr__(self, f.name, tuple(v))


@dataclass(frozen=True)
class LocationsConfig(_Normalised):
    count: int = _p(2, 1, 10_000)
    val_count: int = _p(1, 0, 10_000)  # the last val_count locations form the (geographically disjoint) val split
    size: tuple[float, float] = _r((140.0, 140.0), 40.0, 5000.0, "m")  # mapped area along world x, y
    label_resolution: float = _p(0.05, 0.005, 0.05, "m")  # texel size of the label / albedo rasters
    height_resolution: float = _p(0.25, 0.01, 2.0, "m")  # spacing of the ground height grid


@dataclass(frozen=True)
class RoadsConfig(_Normalised):
    grid: tuple[int, int] = _p((2, 1), 1, 20, kind="each")  # intersections along x and y
    block_length: tuple[float, float] = _r((55.0, 75.0), 30.0, 1000.0, "m")  # spacing of neighbouring intersections
    node_jitter: float = _p(4.0, 0.0, 30.0, "m")
    arm_tilt: float = _p(8.0, 0.0, 30.0, "deg")  # roads leaving the area deviate from the axis by up to this
    arm_drop_prob: float = _p(0.25, 0.0, 1.0)  # an arm is dropped (T-junction) if its node keeps >= 3 arms
    curve_prob: float = _p(0.5, 0.0, 1.0)
    curve_offset: tuple[float, float] = _r((4.0, 10.0), 0.0, 100.0, "m")  # lateral bow of a curved inner road
    arm_bend_angle: tuple[float, float] = _r((15.0, 40.0), 0.0, 75.0, "deg")  # turn of a curved outer road
    min_curve_radius: float = _p(35.0, 10.0, 10_000.0, "m")
    lanes_per_direction: tuple[int, int] = _r((1, 2), 1, 3)
    lane_width: tuple[float, float] = _r((3.0, 3.75), 2.0, 5.0, "m", closed=False)
    parking_prob: float = _p(0.6, 0.0, 1.0)  # per road side: a parking strip along the curb
    parking_width: float = _p(2.3, 1.5, 4.0, "m")
    corner_radius: tuple[float, float] = _r((4.0, 8.0), 0.5, 30.0, "m")  # curb fillet at junction corners


@dataclass(frozen=True)
class MarkingsConfig(_Normalised):
    paint_width: tuple[float, float] = _r((0.1, 0.2), 0.05, 0.5, "m")
    dash_length: tuple[float, float] = _r((2.0, 3.0), 0.3, 20.0, "m")
    gap_length: tuple[float, float] = _r((3.0, 6.0), 0.3, 30.0, "m")
    double_centre_prob: float = _p(0.5, 0.0, 1.0)  # double solid centre line, else a single dashed one
    centre_gap: float = _p(0.15, 0.05, 0.5, "m")  # between the two lines of a double centre line
    yellow_centre_prob: float = _p(0.5, 0.0, 1.0)
    solid_lane_line_prob: float = _p(0.15, 0.0, 1.0)  # a lane line between same-direction lanes is solid
    solid_approach_prob: float = _p(0.3, 0.0, 1.0)  # a dashed lane line turns solid before the stop line
    solid_approach_length: tuple[float, float] = _r((8.0, 15.0), 0.0, 100.0, "m")
    crosswalk_prob: float = _p(0.85, 0.0, 1.0)  # per junction arm
    crosswalk_width: tuple[float, float] = _r((3.0, 4.5), 1.0, 10.0, "m")  # extent along the road
    crosswalk_setback: tuple[float, float] = _r((0.5, 1.5), 0.0, 10.0, "m")  # from the junction mouth
    zebra_stripe: tuple[float, float] = _r((0.4, 0.6), 0.1, 2.0, "m")
    zebra_gap: tuple[float, float] = _r((0.4, 0.7), 0.1, 2.0, "m")
    stop_line_prob: float = _p(0.8, 0.0, 1.0)
    stop_line_width: tuple[float, float] = _r((0.3, 0.5), 0.1, 1.0, "m")
    arrow_prob: float = _p(0.6, 0.0, 1.0)  # per lane approaching a junction
    text_prob: float = _p(0.35, 0.0, 1.0)  # per lane approaching a junction (beside an arrow)
    texts: tuple[str, ...] = ("STOP", "SLOW", "BUS", "30")
    manholes_per_100m: float = _p(2.0, 0.0, 50.0)
    wear: tuple[float, float] = _r((0.0, 0.5), 0.0, 1.0)  # paint contrast lost to wear, per location


@dataclass(frozen=True)
class RoadsideConfig(_Normalised):
    curb_height: tuple[float, float] = _r((0.1, 0.18), 0.0, 0.5, "m")
    curb_width: float = _p(0.25, 0.1, 1.0, "m")
    sidewalk_width: tuple[float, float] = _r((2.0, 4.0), 0.5, 15.0, "m")
    driveways_per_100m: float = _p(2.0, 0.0, 30.0)  # per road side
    driveway_width: tuple[float, float] = _r((3.0, 5.0), 1.5, 15.0, "m")
    driveway_length: tuple[float, float] = _r((5.0, 10.0), 0.0, 50.0, "m")  # beyond the sidewalk
    curb_cut_ramp: float = _p(1.0, 0.1, 5.0, "m")  # sidewalk ramp length at curb cuts


@dataclass(frozen=True)
class ElevationConfig(_Normalised):
    slope: tuple[float, float] = _r((0.0, 0.3), 0.0, 15.0, "%")  # grade of the whole area, random direction
    undulation: tuple[float, float] = _r((0.05, 0.15), 0.0, 5.0, "m")  # amplitude of long waves
    undulation_wavelength: tuple[float, float] = _r((60.0, 150.0), 5.0, 10_000.0, "m")
    camber: float = _p(2.0, 0.0, 10.0, "%")  # cross slope of the road from the crown to the curb
    camber_cap: float = _p(3.5, 0.0, 30.0, "m")  # the crown is flat farther than this from the curb
    sidewalk_cross_slope: float = _p(1.5, 0.0, 10.0, "%")  # rising away from the curb
    terrain_roughness: float = _p(0.08, 0.0, 2.0, "m")


@dataclass(frozen=True)
class ObjectsConfig(_Normalised):
    building_prob: float = _p(0.85, 0.0, 1.0)  # per frontage slot along a curb
    building_frontage: tuple[float, float] = _r((10.0, 25.0), 2.0, 200.0, "m")
    building_depth: tuple[float, float] = _r((8.0, 16.0), 2.0, 200.0, "m")
    building_height: tuple[float, float] = _r((5.0, 18.0), 2.0, 300.0, "m")
    building_setback: tuple[float, float] = _r((1.0, 6.0), 0.0, 100.0, "m")  # beyond the sidewalk
    building_gap: tuple[float, float] = _r((1.0, 8.0), 0.0, 100.0, "m")
    pole_spacing: tuple[float, float] = _r((20.0, 35.0), 2.0, 1000.0, "m")
    street_light_prob: float = _p(0.6, 0.0, 1.0)  # a pole is a street light (with an arm over the road)
    pole_height: tuple[float, float] = _r((4.0, 8.0), 1.0, 30.0, "m")
    tree_spacing: tuple[float, float] = _r((8.0, 18.0), 2.0, 1000.0, "m")
    tree_prob: float = _p(0.6, 0.0, 1.0)  # per tree slot
    trunk_height: tuple[float, float] = _r((1.8, 3.0), 0.5, 20.0, "m")
    crown_radius: tuple[float, float] = _r((1.2, 2.5), 0.3, 15.0, "m")


@dataclass(frozen=True)
class TrafficConfig(_Normalised):
    parked_per_100m: float = _p(10.0, 0.0, 20.0)  # per parking strip; at most ~15 fit
    moving_vehicles: int = _p(6, 0, 500)  # per trip, on other lanes than the ego's
    lead_vehicle_prob: float = _p(0.3, 0.0, 1.0)  # a vehicle drives ahead of the ego in its lane
    vehicle_speed: tuple[float, float] = _r((4.0, 11.0), 0.0, 50.0, "m/s")
    truck_prob: float = _p(0.1, 0.0, 1.0)
    bus_prob: float = _p(0.05, 0.0, 1.0)
    clearance: float = _p(1.0, 0.0, 10.0, "m")  # between vehicle boxes (and the ego) at every frame


@dataclass(frozen=True)
class LightingConfig(_Normalised):
    sun_elevation: tuple[float, float] = _r((30.0, 60.0), -90.0, 90.0, "deg")
    sun_intensity: float = _p(1.0, 0.0, 10.0)
    ambient: float = _p(0.35, 0.0, 10.0)
    sky_colour: tuple[float, float, float] = (0.62, 0.74, 0.92)
    headlights: float = _p(0.0, 0.0, 10.0)
    exposure: float = _p(1.0, 0.01, 100.0)
    noise_std: float = _p(0.01, 0.0, 1.0)
    shadows: bool = True


@dataclass(frozen=True)
class LightingPresets(_Normalised):
    day: LightingConfig = field(default_factory=LightingConfig)
    dusk: LightingConfig = field(
        default_factory=lambda: LightingConfig(
            sun_elevation=(3.0, 10.0), sun_intensity=0.55, ambient=0.18, sky_colour=(0.85, 0.55, 0.38),
            headlights=0.3, exposure=1.8, noise_std=0.02, shadows=True,
        )
    )
    night: LightingConfig = field(
        default_factory=lambda: LightingConfig(
            sun_elevation=(-30.0, -10.0), sun_intensity=0.0, ambient=0.03, sky_colour=(0.02, 0.03, 0.06),
            headlights=1.0, exposure=4.0, noise_std=0.04, shadows=False,
        )
    )


TIMES_OF_DAY = ("day", "dusk", "night")


@dataclass(frozen=True)
class TripsConfig(_Normalised):
    per_location: int = _p(3, 1, 10_000)
    duration: float = _p(8.0, 0.1, 3600.0, "s")  # rounded to whole keyframe intervals
    speed: tuple[float, float] = _r((6.0, 9.0), 0.5, 50.0, "m/s")
    keyframe_hz: float = _p(2.0, 0.1, 100.0, "Hz")
    sweeps_per_keyframe: int = _p(1, 0, 50)  # intermediate frames between two keyframes
    times_of_day: tuple[str, ...] = ("day", "night", "dusk")  # trip k gets entry k % len
    lighting: LightingPresets = field(default_factory=LightingPresets)
    alignment_translation_std: float = _p(0.2, 0.0, 50.0, "m")  # per trip and axis, recorded vs true
    alignment_yaw_std: float = _p(0.3, 0.0, 45.0, "deg")
    lateral_wander: float = _p(0.15, 0.0, 1.0, "m")  # slow drift of the ego around its lane centre
    border_margin: float = _p(20.0, 0.0, 1000.0, "m")  # trips keep this far inside the mapped area


@dataclass(frozen=True)
class CameraMount(_Normalised):
    name: str = "CAM_FRONT"
    position: tuple[float, float, float] = (1.70, 0.0, 1.51)  # ego frame, m
    yaw: float = _p(0.0, -180.0, 180.0, "deg")  # optical axis, counter-clockwise from ego x
    pitch: float = _p(0.0, -45.0, 45.0, "deg")  # positive looks down
    hfov: float = _p(64.0, 10.0, 170.0, "deg")  # horizontal field of view


# nuScenes-like mounts (positions and yaws rounded from the public calibration).
NUSCENES_CAMERAS: tuple[CameraMount, ...] = (
    CameraMount("CAM_FRONT", (1.70, 0.02, 1.51), 0.0, 0.0, 64.0),
    CameraMount("CAM_FRONT_RIGHT", (1.55, -0.49, 1.50), -55.0, 0.0, 64.0),
    CameraMount("CAM_FRONT_LEFT", (1.52, 0.49, 1.51), 55.0, 0.0, 64.0),
    CameraMount("CAM_BACK", (0.03, 0.0, 1.57), 180.0, 0.0, 90.0),
    CameraMount("CAM_BACK_LEFT", (1.04, 0.48, 1.56), 110.0, 0.0, 64.0),
    CameraMount("CAM_BACK_RIGHT", (1.04, -0.48, 1.56), -110.0, 0.0, 64.0),
)


@dataclass(frozen=True)
class LidarConfig(_Normalised):
    beams: int = _p(32, 1, 512)
    elevation: tuple[float, float] = _r((-30.67, 10.67), -90.0, 90.0, "deg")  # lowest, highest beam
    azimuth_steps: int = _p(1024, 8, 16384)  # firings per revolution
    position: tuple[float, float, float] = (0.94, 0.0, 1.84)  # ego frame, m
    max_range: float = _p(70.0, 1.0, 1000.0, "m")
    range_noise_std: float = _p(0.02, 0.0, 5.0, "m")


@dataclass(frozen=True)
class RigConfig(_Normalised):
    cameras: tuple[CameraMount, ...] = NUSCENES_CAMERAS
    image_width: int = _p(800, 8, 10_000, "px")
    image_height: int = _p(225, 4, 10_000, "px")  # after cropping the top (sky) part
    crop_top_fraction: float = _p(0.5, 0.0, 0.9, closed=True)  # of the uncropped image height
    principal_y_fraction: float = _p(0.546, 0.0, 1.0)  # cy of the uncropped image / its height
    lidar: LidarConfig = field(default_factory=LidarConfig)


@dataclass(frozen=True)
class WorldConfig(_Normalised):
    name: str = "default"
    seed: int = 0
    locations: LocationsConfig = field(default_factory=LocationsConfig)
    roads: RoadsConfig = field(default_factory=RoadsConfig)
    markings: MarkingsConfig = field(default_factory=MarkingsConfig)
    roadside: RoadsideConfig = field(default_factory=RoadsideConfig)
    elevation: ElevationConfig = field(default_factory=ElevationConfig)
    objects: ObjectsConfig = field(default_factory=ObjectsConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    trips: TripsConfig = field(default_factory=TripsConfig)
    rig: RigConfig = field(default_factory=RigConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        validate(self)


def _fmt(v: Any) -> str:
    if isinstance(v, tuple):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return f"{v:g}" if isinstance(v, float) else repr(v) if isinstance(v, str) else str(v)


def _check_bounds(obj: Any, path: str) -> None:
    for f in fields(obj):
        v, where = getattr(obj, f.name), f"{path}.{f.name}"
        if is_dataclass(v):
            _check_bounds(v, where)
            continue
        if isinstance(v, tuple) and v and is_dataclass(v[0]):
            for i, item in enumerate(v):
                _check_bounds(item, f"{where}[{i}]")
            continue
        if "bounds" not in f.metadata:
            continue
        lo, hi = f.metadata["bounds"]
        unit = f" {f.metadata['unit']}" if f.metadata["unit"] else ""
        closed = f.metadata["closed"]
        interval = f"[{lo:g}, {hi:g}]" if closed else f"({lo:g}, {hi:g})"
        kind = f.metadata["kind"]
        if kind != "scalar" and (not isinstance(v, tuple) or len(v) != 2):
            raise ValueError(f"{where}: must be a pair, got {_fmt(v)}")
        vals = v if kind != "scalar" else (v,)
        for x in vals:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise ValueError(f"{where}: must be a number, got {x!r}")
            ok = lo <= x <= hi if closed else lo < x < hi
            if not ok:
                raise ValueError(f"{where}: must be in {interval}{unit}, got {_fmt(v)}")
        if kind == "range" and v[0] > v[1]:
            raise ValueError(f"{where}: must be (min, max) with min <= max, got {_fmt(v)}")


def _is_multiple(a: float, b: float) -> bool:
    n = a / b
    return abs(n - round(n)) < 1e-6


def validate(cfg: WorldConfig) -> None:
    """Raise ValueError naming the first invalid field of cfg (dotted path under 'world')."""
    _check_bounds(cfg, "world")
    loc, rig, trips = cfg.locations, cfg.rig, cfg.trips
    if loc.val_count > loc.count:
        raise ValueError(f"world.locations.val_count: must be <= world.locations.count ({loc.count}), got {loc.val_count}")
    if not _is_multiple(loc.height_resolution, loc.label_resolution):
        raise ValueError(
            f"world.locations.height_resolution: must be a multiple of label_resolution ({loc.label_resolution:g} m), "
            f"got {loc.height_resolution:g}"
        )
    for i, s in enumerate(loc.size):
        if not _is_multiple(s, loc.height_resolution):
            raise ValueError(
                f"world.locations.size: each side must be a multiple of height_resolution ({loc.height_resolution:g} m), "
                f"got {_fmt(loc.size)}"
            )
    bad = [t for t in trips.times_of_day if t not in TIMES_OF_DAY]
    if not trips.times_of_day or bad:
        raise ValueError(f"world.trips.times_of_day: must be a non-empty list of {TIMES_OF_DAY}, got {_fmt(trips.times_of_day)}")
    names = [c.name for c in rig.cameras]
    if not names or len(set(names)) != len(names):
        raise ValueError(f"world.rig.cameras: need at least one camera with unique names, got {names}")
    for i, c in enumerate(rig.cameras):
        if len(c.position) != 3:
            raise ValueError(f"world.rig.cameras[{i}].position: must be (x, y, z), got {_fmt(c.position)}")
    if len(rig.lidar.position) != 3:
        raise ValueError(f"world.rig.lidar.position: must be (x, y, z), got {_fmt(rig.lidar.position)}")
    for name in TIMES_OF_DAY:
        sky = getattr(trips.lighting, name).sky_colour
        if len(sky) != 3 or not all(0.0 <= x <= 1.0 for x in sky):
            raise ValueError(f"world.trips.lighting.{name}.sky_colour: must be 3 values in [0, 1], got {_fmt(sky)}")
    if not cfg.markings.texts or any(not t.strip() for t in cfg.markings.texts):
        raise ValueError(f"world.markings.texts: must be non-empty strings, got {_fmt(cfg.markings.texts)}")
    if cfg.traffic.truck_prob + cfg.traffic.bus_prob > 1.0:
        raise ValueError(
            f"world.traffic.bus_prob: truck_prob + bus_prob must be <= 1, got {cfg.traffic.truck_prob:g} + {cfg.traffic.bus_prob:g}"
        )
