"""World realism switches (issue 17): GT annotation conventions, inter-trip pose error levels, and the
world cache that reuses a world's sensor files when only records (poses, GT) differ."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
import shapely
from hydra import compose, initialize_config_dir

from mapping.configs import register_configs, to_dataclass
from mapping.conventions import MapClass
from mapping.data.io import read_json
from mapping.data.simulate import RECORD_FILES, simulate_world, world_dir
from mapping.data.store import vector_map_to_json
from mapping.data.synthetic import WorldConfig, build_location, plan_trips
from mapping.data.synthetic.config import AnnotationConfig
from mapping.data.synthetic.gt import world_map

CONF = str(Path(__file__).resolve().parents[1] / "conf")
register_configs()


def _world(*overrides: str) -> WorldConfig:
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return to_dataclass(compose("config", overrides=list(overrides)).world, WorldConfig)


def test_existing_world_folders_keep_their_names():
    # hashes of main at d07ad66, before alignment_z_std and annotation existed: simulated worlds stay valid
    assert world_dir(_world(), "d").name == "default-e2c5ea5d49a6"
    assert world_dir(_world("world=tiny"), "d").name == "tiny-ba0d3ae7cf41"
    assert world_dir(_world("+pose_error=default"), "d").name == "default-e2c5ea5d49a6"
    assert world_dir(_world("+pose_error=strong"), "d").name != "default-e2c5ea5d49a6"
    assert world_dir(_world("world.annotation.enabled=true"), "d").name != "default-e2c5ea5d49a6"


def test_pose_error_levels_change_only_the_recorded_poses():
    levels = {name: _world("world=tiny", f"+pose_error={name}") for name in ("none", "default", "strong")}
    assert levels["none"].trips.alignment_translation_std == 0 == levels["none"].trips.alignment_z_std
    plans = {}
    for name, cfg in levels.items():
        loc = build_location(cfg, 0)
        plans[name] = plan_trips(cfg, loc)
    for a, b, c in zip(plans["none"], plans["default"], plans["strong"]):
        np.testing.assert_array_equal(a.ego_to_world, a.ego_to_world_true)  # the true-pose control
        for p in (b, c):  # the same drive, traffic and light at every level
            np.testing.assert_array_equal(p.ego_to_world_true, a.ego_to_world_true)
            np.testing.assert_array_equal(p.lighting.sun_direction, a.lighting.sun_direction)
            np.testing.assert_array_equal(p.traffic.parked_boxes, a.traffic.parked_boxes)
        assert b.alignment[2, 3] == 0.0  # the default level has no height error, as before
        off = lambda p: np.linalg.norm(p.ego_to_world[:, :2, 3] - p.ego_to_world_true[:, :2, 3], axis=1).mean()  # noqa: E731
        assert off(c) == pytest.approx(3.0 * off(b), rel=0.1)  # the same draws, scaled (translation 0.6 vs 0.2 m)
    z = np.array([p.alignment[2, 3] for p in plans["strong"]])
    assert np.all(z != 0) and np.all(np.abs(z) < 5 * 0.15)


def test_sensor_files_are_reused_when_only_records_differ(tmp_path):
    base = _world("world=tiny", "world.trips.per_location=1")
    strong = _world("world=tiny", "world.trips.per_location=1", "+pose_error=strong", "world.annotation.enabled=true")
    a = simulate_world(base, tmp_path / "one", device="cpu", progress=False)
    b = simulate_world(strong, tmp_path / "one", device="cpu", progress=False)  # links a's sensor files
    fresh = simulate_world(strong, tmp_path / "two", device="cpu", progress=False)  # renders them
    assert b.meta["sensors_from"] == a.root.name and "sensors_from" not in fresh.meta
    assert b.meta["sensors"] == a.meta["sensors"] == fresh.meta["sensors"]
    ta, tb, tf = a.trips()[0], b.trips()[0], fresh.trips()[0]
    trip_dir = lambda s, t: s.root / t.location / t.token  # noqa: E731
    files = sorted(p.relative_to(trip_dir(fresh, tf)) for p in trip_dir(fresh, tf).rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(trip_dir(b, tb)) for p in trip_dir(b, tb).rglob("*") if p.is_file())
    for rel in files:
        if rel.name in RECORD_FILES:
            continue
        linked, rendered = trip_dir(b, tb) / rel, trip_dir(fresh, tf) / rel
        assert os.path.samefile(linked, trip_dir(a, ta) / rel)
        assert linked.read_bytes() == rendered.read_bytes(), f"{rel}: the render differs from the reused file"
    assert read_json(trip_dir(b, tb) / "trip.json") == read_json(trip_dir(fresh, tf) / "trip.json")
    assert read_json(b.root / "loc00" / "map.json") == read_json(fresh.root / "loc00" / "map.json")
    for fa, fb in zip(ta.frames, tb.frames):
        np.testing.assert_array_equal(fa.ego_to_world_true, fb.ego_to_world_true)
        assert not np.allclose(fa.ego_to_world, fb.ego_to_world)
    assert vector_map_to_json(a.map_world("loc00")) != vector_map_to_json(b.map_world("loc00"))  # annotated GT


def _elements(vmap, cls):
    return [e.points for e in vmap.elements if int(e.cls) == int(cls)]


def test_annotation_draws_the_gt_by_hd_map_conventions():
    cfg = _world("world=tiny")
    exact = build_location(cfg, 0)
    c = AnnotationConfig(enabled=True, boundary_offset_m=0.25, vertex_noise_m=0.0, vertex_spacing_m=2.0,
                         divider_extension_m=(1.0, 1.0), crossing_margin_m=(0.5, 0.5))
    drawn = build_location(dataclasses.replace(cfg, annotation=c), 0)
    np.testing.assert_array_equal(drawn.ground.label, exact.ground.label)  # the world itself is unchanged
    assert vector_map_to_json(exact.map_world) == vector_map_to_json(world_map(
        exact.markings.dividers, exact.markings.crosswalks, exact.network.surface, exact.network.area))
    edge = shapely.MultiLineString([shapely.LineString(p) for p in _elements(exact.map_world, MapClass.BOUNDARY)])
    surface = exact.network.surface
    for line in _elements(drawn.map_world, MapClass.BOUNDARY):
        d = np.array([edge.distance(shapely.Point(p)) for p in line])
        assert np.all(d > 0.2) and np.median(d) < 0.3  # at the curb line, 0.25 m out; chords cut corners a little
        assert not np.any(shapely.contains_xy(surface, line[:, 0], line[:, 1]))  # outside the carriageway
        assert np.all(np.linalg.norm(np.diff(line, axis=0), axis=1) <= 2.0 + 1e-6)  # clicked every <= 2 m
    painted = sum(shapely.LineString(p).length for p in _elements(exact.map_world, MapClass.DIVIDER))
    annotated = sum(shapely.LineString(p).length for p in _elements(drawn.map_world, MapClass.DIVIDER))
    n = len(_elements(exact.map_world, MapClass.DIVIDER))
    assert annotated > painted + 0.9 * n  # 1 m past the paint at each end inside the area (one per arm here)
    stripes = _elements(exact.map_world, MapClass.PED_CROSSING)
    boxes = _elements(drawn.map_world, MapClass.PED_CROSSING)
    assert len(boxes) == len(stripes) > 0
    for box in boxes:
        assert len(box) == 5 and np.allclose(box[0], box[-1])  # the annotator's four corners, closed
        poly = shapely.Polygon(box)
        inner = max((shapely.Polygon(s) for s in stripes), key=lambda s: s.intersection(poly).area)
        assert poly.area > inner.area and poly.buffer(0.01).contains(inner)  # grown beyond the stripes
        assert poly.difference(surface.buffer(0.05)).area < 0.01 * poly.area  # curb to curb, not beyond


def test_bad_annotation_config_names_the_field():
    with pytest.raises(ValueError, match=r"world\.annotation\.vertex_spacing_m"):
        WorldConfig(annotation=AnnotationConfig(vertex_spacing_m=0.0))
    with pytest.raises(ValueError, match=r"world\.trips\.alignment_z_std"):
        _world("world.trips.alignment_z_std=-1")


def test_labels_scored_against_annotated_gt_of_the_same_sensors(tmp_path):
    from engine.recon.config import ReconConfig
    from mapping.data.io import DataError
    from mapping.labels.pipeline import make_pseudolabels
    from mapping.labels.post import PostConfig
    from mapping.semantics.segmenters import SegmenterConfig
    from scripts.score_labels import score

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        rc = to_dataclass(compose("config", overrides=["recon=tiny"]).recon, ReconConfig)
    base = simulate_world(_world("world=tiny"), tmp_path, device="cpu", progress=False)
    labels = make_pseudolabels(base, rc, SegmenterConfig(), PostConfig(), tmp_path, progress=False)
    drawn = simulate_world(_world("world=tiny", "world.annotation.enabled=true"), tmp_path, device="cpu", progress=False)
    same, other = score(labels.root, base.root), score(labels.root, drawn.root)
    assert same["ap"]["all"]["full"] == score(labels.root, base.root)["ap"]["all"]["full"]
    assert other["gt_world"] == str(drawn.root) and other["ap"]["all"]["full"] != same["ap"]["all"]["full"]
    moved = simulate_world(_world("world=tiny", "+pose_error=strong"), tmp_path, device="cpu", progress=False)
    with pytest.raises(DataError, match="recorded keyframe poses"):
        score(labels.root, moved.root)
    elsewhere = simulate_world(_world("world=tiny", "world.seed=3"), tmp_path / "x", device="cpu", progress=False)
    with pytest.raises(DataError, match="sensor data"):
        score(labels.root, elsewhere.root)
