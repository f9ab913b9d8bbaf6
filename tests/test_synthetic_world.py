"""The synthetic world: config, geometry, GT map, trips, rig (host code; no rendering)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import shapely
from hydra import compose, initialize_config_dir

from engine.sim.scene import ground_height_at
from mapping.configs import register_configs, to_dataclass
from mapping.conventions import BEV, MapClass, RoadClass
from mapping.data.records import MapElement, VectorMap
from mapping.data.synthetic import (
    WorldConfig, build_location, gt_in_ego, make_lidar, make_rig, planar_pose, plan_trips, sample_labels,
    world_bev_labels,
)  # fmt: skip
from mapping.data.synthetic.config import RoadsConfig, TripsConfig
from mapping.data.synthetic.location import build_world, stream
from mapping.data.synthetic.markings import layout_markings
from mapping.data.synthetic.meshes import BUS, CAR, TRUCK
from mapping.data.synthetic.roads import MIN_FREE_LENGTH, build_network
from mapping.data.synthetic.trips import draw_alignment, ego_boxes, plan_trip
from mapping.semantics.taxonomy import FINE_TO_ROAD_LUT, fine_id

CONF = Path(__file__).resolve().parents[1] / "conf"
PAINT = (fine_id("marking--continuous--dashed"), fine_id("marking--continuous--solid"))
ROAD_LEVEL = {int(RoadClass.ROAD), int(RoadClass.LANE_MARKING), int(RoadClass.CROSSWALK)}
NON_MAP_PAINT = (*range(39, 45), 51, 54)  # arrows, stop line, text


def _world(name: str, *overrides: str) -> WorldConfig:
    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        node = compose("config", overrides=[f"world={name}", *overrides]).world
    return to_dataclass(node, WorldConfig)


@pytest.fixture(scope="module")
def tiny() -> WorldConfig:
    return _world("tiny")


@pytest.fixture(scope="module")
def tiny_world(tiny):
    loc = build_location(tiny, 0)
    return loc, plan_trips(tiny, loc)


@pytest.fixture(scope="module")
def default_world():
    cfg = _world("default")
    t0 = time.perf_counter()
    loc = build_location(cfg, 0)
    t1 = time.perf_counter()
    plans = plan_trips(cfg, loc)
    t2 = time.perf_counter()
    print(f"\ndefault location {loc.ground.label.shape} built in {t1 - t0:.2f} s, {len(plans)} trips planned in {t2 - t1:.2f} s")
    return cfg, loc, plans


def _near(mask: np.ndarray, radius_px: int) -> np.ndarray:
    k = 2 * radius_px + 1
    return cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0


def _pixels(ground, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ix = np.floor((xy[:, 0] - ground.origin[0]) / ground.resolution).astype(int)
    iy = np.floor((xy[:, 1] - ground.origin[1]) / ground.resolution).astype(int)
    h, w = ground.label.shape
    ok = (ix >= 2) & (ix < w - 2) & (iy >= 2) & (iy < h - 2)
    return iy[ok], ix[ok]


def _samples(points: np.ndarray, step: float = 0.25) -> np.ndarray:
    line = shapely.LineString(points)
    return np.asarray([line.interpolate(d).coords[0] for d in np.arange(0.0, line.length, step)] + [points[-1]])


# ------------------------------------------------------------------ config


@pytest.mark.parametrize("name", ["tiny", "default", "large"])
def test_every_world_option_composes(name):
    cfg = _world(name)
    assert cfg.name == name
    assert isinstance(cfg.roads.lane_width, tuple) and isinstance(cfg.rig.cameras, tuple)
    hash(cfg)  # frozen and hashable: tuples, not lists, after OmegaConf
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3  # type: ignore[misc]


@pytest.mark.parametrize(
    "override, field",
    [
        ("world.roads.lane_width=[9,9.5]", "world.roads.lane_width"),
        ("world.roads.lanes_per_direction=[1,4]", "world.roads.lanes_per_direction"),
        ("world.trips.speed=[9,6]", "world.trips.speed"),
        ("world.locations.label_resolution=0.1", "world.locations.label_resolution"),
        ("world.locations.val_count=5", "world.locations.val_count"),
        ("world.locations.height_resolution=0.27", "world.locations.height_resolution"),
        ("world.trips.times_of_day=[noon]", "world.trips.times_of_day"),
        ("world.markings.paint_width=[0.1,0.9]", "world.markings.paint_width"),
        ("world.rig.lidar.beams=0", "world.rig.lidar.beams"),
    ],
)
def test_invalid_config_names_the_field(override, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.") + ":"):
        _world("tiny", override)


def test_invalid_config_message_and_direct_construction():
    with pytest.raises(ValueError, match=r"world\.roads\.lane_width: must be in \(2, 5\) m, got \[9, 9\.5\]"):
        WorldConfig(roads=RoadsConfig(lane_width=(9.0, 9.5)))
    with pytest.raises(ValueError, match=r"world\.trips\.alignment_yaw_std"):
        WorldConfig(trips=TripsConfig(alignment_yaw_std=-1.0))
    with pytest.raises(ValueError, match=r"world\.rig\.cameras"):
        cams = WorldConfig().rig.cameras
        WorldConfig(rig=dataclasses.replace(WorldConfig().rig, cameras=(cams[0], cams[0])))
    with pytest.raises(ValueError, match=r"^index must be in"):
        build_location(WorldConfig(), 7)


@pytest.mark.parametrize("seed", range(5))
def test_large_world_road_networks_fit(seed):
    """The large preset's road layout (the part that can reject a config) builds for every location."""
    cfg = dataclasses.replace(_world("large"), seed=seed)
    for i in range(cfg.locations.count):
        net = build_network(cfg, stream(cfg, i, "roads"))
        inner = [r for r in net.roads if -1 not in r.nodes]
        assert len(inner) == 7 and len(net.junctions) == 6  # a 3 x 2 grid: 7 roads between junctions
        assert min(r.length - sum(r.mouth) for r in inner) >= MIN_FREE_LENGTH
        assert max(r.lanes for r in net.roads) <= 3


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(5))
def test_large_world_builds(seed):
    """Every location of the large preset builds completely and plans its trips (no rendering)."""
    cfg = dataclasses.replace(_world("large"), seed=seed)
    world = build_world(cfg)
    assert [loc.split for loc in world] == ["train"] * 6 + ["val"] * 2
    for loc in world:
        assert len(loc.map_world.of_class(MapClass.BOUNDARY)) > 0
        assert len(plan_trips(cfg, loc)) == cfg.trips.per_location


# ------------------------------------------------------------------ determinism


def _fingerprint(loc, plans) -> list[np.ndarray]:
    out = [loc.ground.label, loc.ground.albedo, loc.ground.height, loc.objects.vertices, loc.objects.object_albedo]
    out += [e.points for e in loc.map_world.elements]
    for p in plans:
        out += [p.ego_to_world_true, p.ego_to_world, p.traffic.parked.vertices, p.lighting.sun_direction]
        out += [p.dynamic_meshes(i).vertices for i in range(p.num_frames)]
    return out


def test_same_seed_gives_identical_world(tiny, tiny_world):
    loc = build_location(tiny, 0)
    a, b = _fingerprint(*tiny_world), _fingerprint(loc, plan_trips(tiny, loc))
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_a_trip_depends_only_on_its_index(tiny, tiny_world):
    loc, plans = tiny_world
    alone = plan_trip(tiny, loc, 1)
    np.testing.assert_array_equal(alone.ego_to_world, plans[1].ego_to_world)
    np.testing.assert_array_equal(alone.traffic.vehicle_poses, plans[1].traffic.vehicle_poses)


def test_different_seeds_differ(tiny, tiny_world):
    other = dataclasses.replace(tiny, seed=tiny.seed + 1)
    loc = build_location(other, 0)
    assert not np.array_equal(loc.ground.label, tiny_world[0].ground.label)
    assert not np.array_equal(loc.ground.height, tiny_world[0].ground.height)
    plans = plan_trips(other, loc)
    assert not np.allclose(plans[0].ego_to_world_true[0], tiny_world[1][0].ego_to_world_true[0])


# ------------------------------------------------------------------ geometry and GT map


def test_ground_and_objects_are_well_formed(default_world):
    cfg, loc, _ = default_world
    g = loc.ground
    assert g.resolution <= 0.05
    h, w = g.label.shape
    assert g.height.shape == (round(h * g.resolution / g.height_resolution) + 1, round(w * g.resolution / g.height_resolution) + 1)
    ids = set(np.unique(g.label).tolist())
    for name in ("construction--flat--road", "construction--barrier--curb", "sidewalk", "terrain", "curb-cut",
                 "driveway", "marking--discrete--crosswalk-zebra", "marking--discrete--stop-line", "object--manhole"):
        assert fine_id(name) in ids, name  # fmt: skip
    assert ids & set(PAINT) == set(PAINT)
    relief = float(g.height.max() - g.height.min())
    assert 0.05 < relief < 2.0  # gentle: tenths of a metre over the area
    # the curb: sidewalk stands higher than the adjacent road by about the curb height
    road = g.label == fine_id("construction--flat--road")
    walk = g.label == fine_id("sidewalk")
    f = round(g.height_resolution / g.resolution)
    lab_v = g.label[:: f, :: f][: g.height.shape[0], : g.height.shape[1]]
    z_v = g.height[: lab_v.shape[0], : lab_v.shape[1]]
    walk_v, road_v = lab_v == fine_id("sidewalk"), lab_v == fine_id("construction--flat--road")
    near = _near(road_v, 12) & walk_v  # sidewalk within 3 m of road
    step = np.median(z_v[near]) - np.median(z_v[_near(walk_v, 12) & road_v])
    lo, hi = cfg.roadside.curb_height
    assert lo - 0.02 < step < hi + 0.08, step
    assert road.any() and walk.any()
    labels = set(loc.objects.object_label.tolist())
    assert labels <= {27, 64, 84, 85} and {27, 64} <= labels
    _check_outward(loc.objects)


def _check_outward(meshes) -> None:
    """Every part (connected set of faces) is convex: its face normals point away from its centre."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v = meshes.vertices.astype(np.float64)
    f = meshes.faces
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(v), len(v)))
    _, part = connected_components(graph, directed=False)
    centre = np.zeros((part.max() + 1, 3))
    np.add.at(centre, part, v)
    centre /= np.bincount(part)[:, None]
    tri = v[f]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    outward = ((tri.mean(1) - centre[part[f[:, 0]]]) * normal).sum(1)
    assert (outward > 0).all()


def test_dividers_lie_on_paint(default_world):
    cfg, loc, _ = default_world
    g = loc.ground
    paint_near = _near(np.isin(g.label, PAINT), 4)  # 0.2 m: a double centre line's GT runs between its lines
    dividers = loc.map_world.of_class(MapClass.DIVIDER)
    assert len(dividers) >= 4
    min_duty = cfg.markings.dash_length[0] / (cfg.markings.dash_length[0] + cfg.markings.gap_length[1])
    inner = shapely.box(*loc.area).buffer(-0.5)
    for e in dividers:
        iy, ix = _pixels(g, _samples(e.points))
        on = paint_near[iy, ix]
        assert on.mean() > 0.8 * min_duty
        assert np.isin(g.label[iy, ix], [*PAINT, fine_id("construction--flat--road")]).all()
        for end, hit in ((e.points[0], on[0]), (e.points[-1], on[-1])):
            assert hit or not inner.contains(shapely.Point(end))  # a dashed line starts and ends with a dash


def test_boundaries_follow_the_curb(default_world):
    _, loc, _ = default_world
    g = loc.ground
    road_level = _near(np.isin(FINE_TO_ROAD_LUT[g.label], list(ROAD_LEVEL)), 3)
    curb = _near(np.isin(g.label, [fine_id("construction--barrier--curb"), fine_id("curb-cut")]), 3)
    bounds = loc.map_world.of_class(MapClass.BOUNDARY)
    assert bounds
    for e in bounds:
        iy, ix = _pixels(g, _samples(e.points))
        assert (road_level[iy, ix] & curb[iy, ix]).mean() > 0.99


def test_crosswalk_polygons_outline_the_zebra(default_world):
    _, loc, _ = default_world
    g = loc.ground
    zebra = g.label == fine_id("marking--discrete--crosswalk-zebra")
    inside_any = np.zeros(g.label.shape, np.uint8)
    walks = loc.map_world.of_class(MapClass.PED_CROSSING)
    assert walks
    for e in walks:
        assert np.allclose(e.points[0], e.points[-1]) and shapely.Polygon(e.points).exterior.is_ccw
        mask = np.zeros(g.label.shape, np.uint8)
        uv = np.round(((e.points - g.origin) / g.resolution - 0.5) * 8).astype(np.int32)
        cv2.fillPoly(mask, [uv.reshape(-1, 1, 2)], 1, shift=3)
        inside_any |= mask
        assert zebra[mask > 0].mean() > 0.35  # stripes and gaps about equally wide
    assert (_near(inside_any > 0, 1) | ~zebra).all()  # no zebra paint outside a crosswalk polygon


def test_arrows_and_text_are_road_paint_not_map(default_world):
    _, loc, _ = default_world
    g = loc.ground
    arrows = np.isin(g.label, list(range(39, 45)))
    text = g.label == fine_id("marking--discrete--text")
    assert arrows.sum() > 100 and text.sum() > 20
    assert (FINE_TO_ROAD_LUT[list(NON_MAP_PAINT)] == RoadClass.ROAD).all()
    ring = _near(arrows | text, 3) & ~(arrows | text)
    assert np.isin(FINE_TO_ROAD_LUT[g.label[ring]], [RoadClass.ROAD, RoadClass.LANE_MARKING]).all()
    # no map element passes over an arrow or text
    non_map = _near(arrows | text, 2)
    for e in loc.map_world.elements:
        iy, ix = _pixels(g, _samples(e.points, 0.1))
        assert not non_map[iy, ix].any()


def test_turn_arrows_keep_clear_of_dividers_and_curbs():
    """Every location's arrows stay inside their lane (network and paint only, no ground raster)."""
    cfg = _world("default")
    count = 0
    for i in range(cfg.locations.count):
        net = build_network(cfg, stream(cfg, i, "roads"))
        marks = layout_markings(cfg, net, stream(cfg, i, "markings"))
        lines = shapely.union_all([shapely.LineString(d) for d in marks.dividers] + [net.surface.boundary])
        for p in marks.paint:
            if p.label in range(39, 45):
                # half the widest paint (0.1 m) plus 3 label texels: the paints never touch
                assert shapely.Polygon(p.outline).distance(lines) > 0.25, f"location {i}: arrow on a lane edge"
                count += 1
    assert count >= 10


def test_non_map_markings_are_not_in_the_map(tiny_world):
    loc, _ = tiny_world
    # centrelines are kept in their own field, not among the map elements
    assert loc.centerlines and all(c.shape[1] == 2 for c in loc.centerlines)
    assert {int(e.cls) for e in loc.map_world.elements} == {0, 1, 2}


# ------------------------------------------------------------------ ego-frame GT


def _on_any(points: np.ndarray, elements, tol: float) -> bool:
    lines = [shapely.LineString(e.points) for e in elements]
    return all(min(l.distance(shapely.Point(p)) for l in lines) < tol for p in points)


def test_ego_gt_equals_world_gt_moved_by_the_pose(tiny_world):
    loc, plans = tiny_world
    pose = plans[0].ego_to_world_true[-1]
    ego = gt_in_ego(loc, pose)
    world_from_ego = planar_pose(pose)
    assert ego.elements
    for e in ego.elements:
        assert BEV.contains(e.points).all()
        back = e.points @ world_from_ego[:2, :2].T + world_from_ego[:2, 2]
        assert _on_any(back, loc.map_world.of_class(e.cls), 1e-6)
        if e.is_polygon:
            assert np.allclose(e.points[0], e.points[-1]) and shapely.Polygon(e.points).exterior.is_ccw
    # and everything of the world map inside the range is in the ego GT
    ego_from_world = np.linalg.inv(world_from_ego)
    for w in loc.map_world.elements:
        pts = _samples(w.points, 0.5) @ ego_from_world[:2, :2].T + ego_from_world[:2, 2]
        inner = pts[(np.abs(pts[:, 0]) < 29.9) & (np.abs(pts[:, 1]) < 14.9)]
        if len(inner):
            assert _on_any(inner, ego.of_class(w.cls), 1e-6)


def test_ego_gt_splits_polylines_and_orients_polygons():
    u_shape = np.array([[0.0, 10.0], [0.0, 20.0], [5.0, 20.0], [5.0, 10.0]])  # leaves y <= 15 and comes back
    clockwise = np.array([[1.0, 1.0], [1.0, 3.0], [3.0, 3.0], [3.0, 1.0], [1.0, 1.0]])
    fake = SimpleNamespace(map_world=VectorMap((MapElement(0, u_shape), MapElement(1, clockwise))))
    out = gt_in_ego(fake, np.eye(4))
    lines = out.of_class(0)
    assert len(lines) == 2
    np.testing.assert_allclose(sorted(l[0, 0] for l in (e.points for e in lines)), [0.0, 5.0])
    assert all(np.abs(e.points[:, 1]).max() <= 15.0 + 1e-9 for e in lines)
    (poly,) = out.of_class(1)
    assert np.allclose(poly.points[0], poly.points[-1]) and shapely.Polygon(poly.points).exterior.is_ccw


def test_world_bev_labels_match_the_ground(tiny_world):
    loc, plans = tiny_world
    pose = plans[1].ego_to_world_true[0]
    grid = BEV.with_resolution(0.25)
    bev = world_bev_labels(loc, pose, grid)
    assert bev.shape == grid.shape and bev.dtype == np.uint8
    wxy = grid.cell_centres_xy() @ planar_pose(pose)[:2, :2].T + planar_pose(pose)[:2, 2]
    fine = sample_labels(loc.ground, wxy)
    on = fine != 255
    np.testing.assert_array_equal(bev[on], FINE_TO_ROAD_LUT[fine[on]])
    r, c = np.round(grid.xy_to_pixel(np.array([1.0, 0.0]))).astype(int)
    assert bev[r, c] in ROAD_LEVEL  # the road just ahead of the ego
    far = world_bev_labels(loc, pose @ _shift(500.0), grid)
    assert (far == RoadClass.MASK).all()


def _shift(x: float) -> np.ndarray:
    t = np.eye(4)
    t[0, 3] = x
    return t


# ------------------------------------------------------------------ trips


def test_trip_frames_and_lighting(default_world):
    cfg, loc, plans = default_world
    tc = cfg.trips
    assert len(plans) == tc.per_location and len({p.token for p in plans}) == len(plans)
    assert {p.time_of_day for p in plans} == set(tc.times_of_day)
    for p in plans:
        dt = np.diff(p.timestamps)
        np.testing.assert_allclose(dt, 1.0 / (tc.keyframe_hz * (tc.sweeps_per_keyframe + 1)))
        keys = p.timestamps[p.is_keyframe]
        np.testing.assert_allclose(np.diff(keys), 1.0 / tc.keyframe_hz)
        assert p.is_keyframe[0] and p.is_keyframe[-1]
        assert np.isclose(np.linalg.norm(p.lighting.sun_direction), 1.0)
    night = [p for p in plans if p.time_of_day == "night"][0]
    day = [p for p in plans if p.time_of_day == "day"][0]
    assert night.lighting.sun_intensity == 0 and night.lighting.headlights > 0 and night.lighting.ambient < day.lighting.ambient
    routes = {p.route_lanes[0] for p in plans}
    assert len(routes) == len(plans)  # different starting lanes / directions


def test_trajectories_stay_in_their_lane_on_the_ground(default_world):
    cfg, loc, plans = default_world
    net = loc.network
    for p in plans:
        xy = p.ego_to_world_true[:, :2, 3]
        cls = FINE_TO_ROAD_LUT[sample_labels(loc.ground, xy)]
        assert np.isin(cls, list(ROAD_LEVEL)).all()
        np.testing.assert_allclose(p.ego_to_world_true[:, 2, 3], ground_height_at(loc.ground, xy), atol=1e-9)
        boxes = ego_boxes(p.ego_to_world_true)
        for b in boxes:  # all four footprint corners on the carriageway
            c, s = np.cos(b[2]), np.sin(b[2])
            corners = b[:2] + np.array([[sx * b[3] / 2, sy * b[4] / 2] for sx in (-1, 1) for sy in (-1, 1)]) @ np.array([[c, s], [-s, c]])
            assert shapely.contains_xy(net.surface, corners[:, 0], corners[:, 1]).all()
        yaw = np.arctan2(p.ego_to_world_true[:, 1, 0], p.ego_to_world_true[:, 0, 0])
        for i, lane_id in enumerate(p.frame_lane):
            lane = net.lanes[lane_id]
            s, t = lane.curve.project(xy[i : i + 1])
            assert abs(t[0]) <= cfg.trips.lateral_wander + 0.05
            if lane.road >= 0:
                road = net.roads[lane.road]
                assert abs(t[0]) + 0.95 < road.lane_width / 2 + 0.05  # the ego (1.9 m wide) fits in its lane
                _, t_road = road.curve.project(xy[i : i + 1])
                assert t_road[0] * lane.direction < 0  # right-hand traffic: right of the centre line
            d = (yaw[i] - lane.curve.heading(s)[0] + np.pi) % (2 * np.pi) - np.pi
            assert abs(d) < np.deg2rad(8)
        rot = p.ego_to_world_true[:, :3, :3]
        np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-9)
        assert np.all(np.abs(np.arcsin(rot[:, 2, 0])) < np.deg2rad(3))  # gentle pitch


def test_alignment_error_applied_as_configured(default_world, tiny):
    cfg, _, plans = default_world
    for p in plans:
        np.testing.assert_allclose(p.ego_to_world, p.alignment[None] @ p.ego_to_world_true, atol=1e-12)
        a = p.alignment
        np.testing.assert_allclose(a[:2, :2] @ a[:2, :2].T, np.eye(2), atol=1e-12)
        np.testing.assert_array_equal(a[2], [0, 0, 1, 0])  # planar: z untouched
    assert len({round(float(p.alignment[0, 3]), 6) for p in plans}) == len(plans)
    rng = np.random.default_rng(1)
    draws = np.stack([draw_alignment(cfg.trips, np.array([30.0, -20.0]), rng) for _ in range(4000)])
    yaw = np.degrees(np.arctan2(draws[:, 1, 0], draws[:, 0, 0]))
    moved = draws[:, :2, :2] @ np.array([30.0, -20.0]) + draws[:, :2, 3] - np.array([30.0, -20.0])
    # 4000 draws: the sample std is within ~3.5 % of the true one with > 99.9 % probability
    assert abs(yaw.std() / cfg.trips.alignment_yaw_std - 1) < 0.05
    assert abs(moved.std(0) / cfg.trips.alignment_translation_std - 1).max() < 0.05
    exact = dataclasses.replace(tiny, trips=dataclasses.replace(tiny.trips, alignment_translation_std=0.0, alignment_yaw_std=0.0))
    loc = build_location(exact, 0)
    for p in plan_trips(exact, loc):
        np.testing.assert_allclose(p.ego_to_world, p.ego_to_world_true, atol=1e-12)


def test_traffic_occludes_but_never_touches_the_ego(default_world):
    cfg, loc, plans = default_world
    bounds = [shapely.LineString(e.points) for e in loc.map_world.of_class(MapClass.BOUNDARY)]
    parked_near_curb = 0
    for p in plans:
        boxes = ego_boxes(p.ego_to_world_true)
        for b in p.traffic.parked_boxes:
            parked_near_curb += min(l.distance(shapely.Point(b[:2])) for l in bounds) < 1.6
        for i in range(p.num_frames):
            m = p.meshes_at(loc, i)
            ego = boxes[i]
            c, s = np.cos(ego[2]), np.sin(ego[2])
            rel = m.vertices[:, :2] - ego[:2]
            local = np.stack([rel @ [c, s], rel @ [-s, c]], -1)
            low = m.vertices[:, 2] < p.ego_to_world_true[i, 2, 3] + 2.2  # street-light heads overhang the road at 4+ m
            inside = (np.abs(local[:, 0]) < ego[3] / 2 + 0.2) & (np.abs(local[:, 1]) < ego[4] / 2 + 0.2) & low
            assert not inside.any(), f"{p.token} frame {i}: a mesh vertex inside the ego"
        labels = set(p.traffic.vehicles_local.object_label.tolist()) | set(p.traffic.parked.object_label.tolist())
        assert labels <= {CAR, TRUCK, BUS}
        _check_outward(p.traffic.parked)
    assert parked_near_curb >= 5  # parked cars along the curbs hide the boundary
    moving = sum(p.traffic.vehicle_visible.any(0).sum() for p in plans)
    assert moving >= len(plans) * cfg.traffic.moving_vehicles // 2


def test_dynamic_meshes_move_and_validate(default_world):
    _, _, plans = default_world
    for p in plans:
        tr = p.traffic
        assert tr.vehicles_local.num_objects > 0
        for i in (0, p.num_frames - 1):
            m = p.dynamic_meshes(i)
            vis = tr.vehicle_visible[i]
            assert m.num_objects == tr.vehicles_local.num_objects  # object slots stable over frames
            assert len(m.vertices) == vis[tr.vertex_vehicle].sum()
            assert set(np.unique(m.face_object).tolist()) == set(np.flatnonzero(vis).tolist())
            assert len(m.faces) == 0 or m.faces.max() < len(m.vertices)
        both = tr.vehicle_visible[0] & tr.vehicle_visible[-1]
        moved = np.linalg.norm(tr.vehicle_poses[-1, both, :2, 3] - tr.vehicle_poses[0, both, :2, 3], axis=1)
        assert (moved > 0.5 * p.timestamps[-1] * 4.0 * 0.9).all()  # all drive at >= 4 m/s (turns shorten a chord)
    with pytest.raises(ValueError, match="frame_index"):
        plans[0].dynamic_meshes(plans[0].num_frames)


# ------------------------------------------------------------------ rig


def test_rig_is_nuscenes_like(tiny):
    cams = make_rig(_world("default"))
    assert [c.name for c in cams] == ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
    front = cams[0]
    assert (front.width, front.height) == (256, 64)
    r = front.cam_to_ego[:3, :3]
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(r), 1.0)
    np.testing.assert_allclose(r[:, 2], [1, 0, 0], atol=1e-12)  # optical axis forward
    np.testing.assert_allclose(r[:, 1], [0, 0, -1], atol=1e-12)  # image down = ego down
    # a far point straight ahead at camera height lands on the principal point, 0.546 of the uncropped
    # 144 rows down, less the 80 cropped rows: just above the crop (the default keeps only ground rows)
    p_ego = np.array([1000.0, front.cam_to_ego[1, 3], front.cam_to_ego[2, 3], 1.0])
    p_cam = np.linalg.inv(front.cam_to_ego) @ p_ego
    uv = front.intrinsics @ p_cam[:3] / p_cam[2]
    np.testing.assert_allclose(uv[:2], [128.0, 0.546 * 144.0 - 80.0], atol=1e-6)
    back = cams[3]
    np.testing.assert_allclose(back.cam_to_ego[:3, 2], [-1, 0, 0], atol=1e-12)
    assert back.intrinsics[0, 0] < front.intrinsics[0, 0]  # the rear camera is wider
    lidar = make_lidar(tiny)
    assert lidar.num_rays == tiny.rig.lidar.beams * tiny.rig.lidar.azimuth_steps
    dirs = lidar.directions()
    assert dirs.shape == (lidar.num_rays, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(lidar.elevations_deg[[0, -1]], tiny.rig.lidar.elevation)
    np.testing.assert_allclose(np.degrees(np.arcsin(dirs[:, 2])).min(), tiny.rig.lidar.elevation[0], atol=1e-9)
    assert lidar.sensor_to_ego[2, 3] == tiny.rig.lidar.position[2]  # mount height
