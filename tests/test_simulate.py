"""End-to-end checks of the simulated world on disk (tiny world, larger images)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from engine.sim.scene import ground_height_at
from mapping.configs import register_configs, to_dataclass
from mapping.conventions import RoadClass
from mapping.data.io import DataError, read_array, read_depth, read_image
from mapping.data.simulate import simulate_world, world_dir
from mapping.data.store import WorldStore
from mapping.data.synthetic import WorldConfig, build_location, gt_in_ego, sample_labels
from mapping.semantics.taxonomy import FINE_TO_ROAD_LUT

CONF = str(Path(__file__).resolve().parents[1] / "conf")
register_configs()


def _world(*overrides: str) -> WorldConfig:
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["world=tiny", *overrides])
    return to_dataclass(cfg.world, WorldConfig)


# 160 x 64 px: fine enough that 0.1-0.2 m paint within ~12 m covers whole pixels
IMAGE = ("world.rig.image_width=160", "world.rig.image_height=64")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    cfg = _world(*IMAGE)
    root = tmp_path_factory.mktemp("data")
    return cfg, root, simulate_world(cfg, root, device="cpu", progress=False)


def test_layout_and_reuse(world):
    cfg, root, store = world
    assert store.root == world_dir(cfg, root)
    locs = store.locations()
    assert len(locs) == 1 and len(locs[0].trips) == 2
    trip = store.trip(locs[0].name, locs[0].trips[0])
    assert len(trip.cameras) == 6 and trip.keyframes
    f = trip.frames[0]
    assert read_image(store.path(f.images["CAM_FRONT"]), rgb=True).shape == (64, 160, 3)
    assert read_image(store.path(f.labels["CAM_FRONT"]), rgb=False).dtype == np.uint8
    assert read_array(store.path(f.lidar), ndim=2, last_dim=5).shape[0] > 0
    mtime = (store.root / "world.json").stat().st_mtime_ns
    again = simulate_world(cfg, root, device="cpu", progress=False)  # reused, nothing rewritten
    assert (again.root / "world.json").stat().st_mtime_ns == mtime


def test_visible_gt_points_project_to_their_ground_class(world):
    cfg, _, store = world
    loc_rec = store.locations()[0]
    loc = build_location(cfg, 0)
    checked = agree = 0
    for token in loc_rec.trips:
        trip = store.trip(loc_rec.name, token)
        for f in trip.keyframes:
            pose = f.ego_to_world_true
            for e in loc.map_world.elements:
                # dense points along the element, on the ground
                seg = np.linspace(0, 1, 8, endpoint=False)
                pts = np.concatenate([a + seg[:, None] * (b - a) for a, b in zip(e.points[:-1], e.points[1:])])
                world_pts = np.concatenate([pts, ground_height_at(loc.ground, pts)[:, None] + 0.005], 1)
                truth = FINE_TO_ROAD_LUT[sample_labels(loc.ground, pts)]
                for cam in trip.cameras:
                    w2c = np.linalg.inv(pose @ cam.cam_to_ego)
                    pc = world_pts @ w2c[:3, :3].T + w2c[:3, 3]
                    ok = (pc[:, 2] > 1.0) & (pc[:, 2] < 12.0)
                    uv = pc[:, :2] / np.maximum(pc[:, 2:], 1e-6) @ cam.intrinsics[:2, :2].T + cam.intrinsics[:2, 2]
                    ok &= (uv[:, 0] >= 1) & (uv[:, 0] < cam.width - 1) & (uv[:, 1] >= 1) & (uv[:, 1] < cam.height - 1)
                    if not ok.any():
                        continue
                    label = FINE_TO_ROAD_LUT[read_image(store.path(f.labels[cam.name]), rgb=False)]
                    depth = read_depth(store.path(f.depths[cam.name]))
                    for (u, v), z, cls in zip(uv[ok], pc[ok, 2], truth[ok]):
                        c, r = int(u), int(v)
                        if abs(depth[r, c] - z) > 0.05 * z:  # occluded (car, pole) or on a depth edge
                            continue
                        checked += 1
                        agree += cls in label[r - 1 : r + 2, c - 1 : c + 2]
    assert checked > 200
    # a few points sit on a paint/road edge thinner than a pixel; the 3x3 window absorbs most
    assert agree / checked > 0.95


def test_lidar_ground_returns_lie_on_the_ground(world):
    cfg, _, store = world
    loc = build_location(cfg, 0)
    trip = store.trips()[0]
    f = trip.frames[0]
    pts = read_array(store.path(f.lidar))
    ground = pts[pts[:, 4] > 0.5]
    assert len(ground) > 50
    wp = ground[:, :3] @ f.ego_to_world_true[:3, :3].T + f.ego_to_world_true[:3, 3]
    err = wp[:, 2] - ground_height_at(loc.ground, wp[:, :2])
    # range noise (std 0.02 m along the beam) is the only error; beams hit the ground obliquely
    assert np.abs(err).max() < 6 * cfg.rig.lidar.range_noise_std


def test_stored_gt_is_world_gt_moved_by_pose(world):
    cfg, _, store = world
    loc = build_location(cfg, 0)
    s = store.samples()[0]
    trip = store.trip(s.location, s.trip)
    true = next(f.ego_to_world_true for f in trip.frames if f.token == s.token)
    expect = gt_in_ego(loc, true)
    assert len(expect.elements) == len(s.map_ego.elements) > 0
    for a, b in zip(expect.elements, s.map_ego.elements):
        assert a.cls == b.cls
        np.testing.assert_allclose(a.points, b.points, atol=1e-4)  # stored with 5 decimals


def test_same_seed_same_bytes(world, tmp_path):
    cfg, _, store = world
    other = simulate_world(_world(*IMAGE, "world.trips.per_location=1"), tmp_path, device="cpu", progress=False)
    a, b = store.trips()[0], other.trips()[0]
    assert a.token == b.token
    for fa, fb in zip(a.frames, b.frames):
        for cam in ("CAM_FRONT", "CAM_BACK"):
            assert store.path(fa.images[cam]).read_bytes() == other.path(fb.images[cam]).read_bytes()
        np.testing.assert_array_equal(read_array(store.path(fa.lidar)), read_array(other.path(fb.lidar)))


def test_resume_after_interruption(tmp_path, monkeypatch):
    cfg = _world("world.trips.per_location=2")
    import mapping.data.simulate as sim

    calls = []
    real = sim._render_trip

    def crash_on_second(out, cfg_, loc, plan, *args):
        calls.append(plan.token)
        if len(calls) == 2:
            raise RuntimeError("simulated crash")
        return real(out, cfg_, loc, plan, *args)

    monkeypatch.setattr(sim, "_render_trip", crash_on_second)
    with pytest.raises(RuntimeError, match="simulated crash"):
        simulate_world(cfg, tmp_path, device="cpu", progress=False)
    root = world_dir(cfg, tmp_path)
    loc = root / "loc00"
    assert not (root / "world.json").exists()
    assert sorted(p.name for p in loc.iterdir() if p.is_dir()) == [calls[0]]  # no partial trip left
    monkeypatch.setattr(sim, "_render_trip", lambda *a: (calls.append(a[3].token), real(*a))[1])
    simulate_world(cfg, tmp_path, device="cpu", progress=False)
    assert calls[2:] == [calls[1]]  # only the missing trip was rendered
    assert len(WorldStore.open(root).trips()) == 2


def _simulate_counting(cfg: WorldConfig, data_root: str, log: str) -> str:
    """Child process: simulate, appending each rendered trip's token to `log`."""
    import mapping.data.simulate as sim

    real = sim._render_trip

    def counted(out, cfg_, loc, plan, *args):
        with open(log, "a") as f:
            f.write(plan.token + "\n")
        return real(out, cfg_, loc, plan, *args)

    sim._render_trip = counted
    return str(simulate_world(cfg, data_root, device="cpu", progress=False).root)


def test_concurrent_processes_render_a_world_once(tmp_path):
    """Two processes asking for the same world (torchrun ranks): one renders, the other waits and reuses."""
    import multiprocessing as mp

    cfg = _world("world.trips.per_location=1")
    logs = [str(tmp_path / f"rendered{i}.txt") for i in range(2)]
    with mp.get_context("spawn").Pool(2) as pool:
        roots = pool.starmap(_simulate_counting, [(cfg, str(tmp_path / "data"), log) for log in logs])
    assert roots[0] == roots[1]
    rendered = [t for log in logs if os.path.exists(log) for t in Path(log).read_text().split()]
    store = WorldStore.open(Path(roots[0]))
    assert sorted(rendered) == sorted(t.token for t in store.trips())  # each trip rendered by one process
    assert not list((tmp_path / "data" / "worlds").glob("*.partial"))


def test_invalid_config_names_the_field():
    with pytest.raises(ValueError, match="world.roads.lane_width"):
        _world("world.roads.lane_width=[9.0,9.5]")


def test_missing_and_corrupt_files_are_named(world, tmp_path):
    _, _, store = world
    with pytest.raises(DataError, match="world.json"):
        WorldStore.open(tmp_path)
    trip = store.trips()[0]
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG not really")
    with pytest.raises(DataError, match="bad.png"):
        read_image(bad)
    meta = json.loads((store.root / "loc00" / trip.token / "trip.json").read_text())
    del meta["frames"][0]["ego_to_world"]
    broken = tmp_path / "trip.json"
    broken.write_text(json.dumps(meta))
    from mapping.data.store import read_trip_json

    with pytest.raises(DataError, match=r"trip.json.*ego_to_world"):
        read_trip_json(broken, prefix="x")
    with pytest.raises(DataError, match="not found"):
        read_depth(tmp_path / "nope.png")
    assert os.path.isdir(store.root)
