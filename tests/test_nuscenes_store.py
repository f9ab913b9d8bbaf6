"""NuScenesStore: a nuScenes-format set exported from the tiny synthetic world, read through the
DataStore protocol and compared with the synthetic WorldStore of the same frames; the LiDAR
ground rule; the reconstruction's per-camera poses and input resizing."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from scipy.spatial import cKDTree

pytest.importorskip("nuscenes.nuscenes", reason="nuscenes-devkit extra not installed")

from _nuscenes_fixtures import export_tiny, gt_gaps  # noqa: E402
from engine.recon.config import ReconConfig  # noqa: E402
from engine.recon.views import resize_view  # noqa: E402
from mapping.data.io import DataError, read_array  # noqa: E402
from mapping.data.lidar import ground_mask, read_frame_lidar  # noqa: E402
from mapping.data.nuscenes.adapter import NuScenesConfig  # noqa: E402
from mapping.data.nuscenes.store import NuScenesStore  # noqa: E402
from mapping.data.source import DataStore, SourceConfig  # noqa: E402
from mapping.labels.reconstruct import load_lidar, load_views  # noqa: E402
from mapping.labels.segment_cache import segment_trip  # noqa: E402
from mapping.semantics.segmenters import SegmenterConfig  # noqa: E402

POSE_ATOL = 1e-12  # quaternion + JSON round trips of the export (test_nuscenes.py)
# The store's GT passes through JSON at 5 decimals (<= 5e-6 m per coordinate, 7.1e-6 m per point)
# on top of the adapter's 1e-6 m agreement with the synthetic truth (test_nuscenes.py).
GT_ATOL_M = 1e-5
LIDAR_ATOL_M = 1e-4  # float32 sensor-frame storage (test_nuscenes.py)


@pytest.fixture(scope="module")
def ex(tmp_path_factory):
    return export_tiny(tmp_path_factory.mktemp("nusc"))


def _cfg(ex, **kw) -> NuScenesConfig:
    return NuScenesConfig(dataroot=str(ex.root), train_scenes=str(ex.root / "splits" / "train.txt"), **kw)


@pytest.fixture(scope="module")
def store(ex, tmp_path_factory):
    return NuScenesStore.open(_cfg(ex), tmp_path_factory.mktemp("data"))


def _shifted(pose, offset):
    out = pose.copy()
    out[:2, 3] += offset
    return out


def test_protocol_and_name(ex, store):
    assert isinstance(store, DataStore) and isinstance(ex.store, DataStore)
    assert store.name.startswith("nuscenes-v1.0-trainval-") and ex.store.name == ex.store.root.name
    assert NuScenesStore.open(_cfg(ex)).name == store.name  # a function of the data and options, not of the instance
    assert NuScenesStore.open(_cfg(ex, sweeps=False)).name != store.name  # other trips: other caches
    assert NuScenesStore.open(_cfg(ex, group_distance_m=200.0)).name == store.name  # only renames locations
    with pytest.raises(ValueError, match="source.kind: unknown source 'kitti'"):
        SourceConfig(kind="kitti")


def test_locations_and_trips(ex, store):
    locs = store.locations()
    scenes = sorted(t.token for t in ex.store.trips())
    assert sorted(t for loc in locs for t in loc.trips) == scenes and all(loc.split == "train" for loc in locs)
    assert len(locs) == 2  # the tiny world's trips stay > 20 m apart: two places
    for loc in locs:
        assert loc.name == f"boston-seaport-{loc.trips[0]}" and store.map_location(loc.name) == "boston-seaport"
        for t in loc.trips:
            trip = store.trip(loc.name, t)
            assert trip.location == loc.name and trip.frames == store.adapter.trip(t).frames
    merged = NuScenesStore.open(_cfg(ex, group_distance_m=200.0))
    assert [loc.trips for loc in merged.locations()] == [tuple(scenes)]  # one place, as the adapter's trip group
    assert store.trips("val") == () and store.samples("val") == ()
    with pytest.raises(KeyError, match="is not in location"):
        store.trip(locs[0].name, locs[1].trips[0])
    with pytest.raises(KeyError, match="no location 'boston-seaport'"):
        store.trip("boston-seaport", scenes[0])
    (ex.root / "none.txt").write_text("scene-9999\n")
    with pytest.raises(DataError, match="no scene is in a split"):
        NuScenesStore.open(NuScenesConfig(dataroot=str(ex.root), train_scenes=str(ex.root / "none.txt"))).locations()


def test_samples_match_synthetic(ex, store):
    """Same frames, same poses (up to the export's offset), calibration, images, LiDAR and GT."""
    syn = {s.token: s for s in ex.store.samples()}
    got = store.samples("train")
    assert len(got) == len(syn) == 4
    compared = 0
    for s in got:
        trip, frame = ex.synthetic_frame(s.token)
        want = syn[frame.token]
        assert s.trip == trip.token and s.location == store.location_of(trip.token)
        assert abs(s.timestamp - want.timestamp) < 1e-9
        np.testing.assert_allclose(s.ego_to_world, _shifted(frame.ego_to_world_true, ex.offset), atol=POSE_ATOL)
        assert [c.name for c in s.cameras] == [c.name for c in want.cameras]
        for c, w in zip(s.cameras, want.cameras):
            np.testing.assert_allclose(c.intrinsics, w.intrinsics, atol=POSE_ATOL)
            np.testing.assert_allclose(c.cam_to_ego, w.cam_to_ego, atol=POSE_ATOL)
            assert (c.width, c.height) == (w.width, w.height)
            assert store.path(s.images[c.name]).read_bytes() == ex.store.path(want.images[c.name]).read_bytes()
        pts = read_lidar_of(store, s)
        np.testing.assert_allclose(pts[:, :3], read_array(ex.store.path(want.lidar), ndim=2)[:, :3], atol=LIDAR_ATOL_M)
        gaps, n = gt_gaps(ex, s.token, s.map_ego)
        assert all(max(g) < GT_ATOL_M for g in gaps.values()), (s.token, gaps)
        compared += n
    assert compared > 20  # the GT comparison saw real content


def read_lidar_of(store, sample):
    trip = store.adapter.trip(sample.trip)
    frame = next(f for f in trip.frames if f.token == sample.token)
    return read_frame_lidar(store.root, frame)


def test_gt_cached_on_disk(ex, store):
    scene = store.locations()[0].trips[0]
    path = store.data_root / "nuscenes" / store.name / "gt" / f"{scene}.json"
    first = store.keyframe_gt(scene)
    cached = json.loads(path.read_text())
    assert path.is_file() and set(cached["samples"]) == set(first)
    assert cached["provenance"]["data_hash"] == store.provenance.data_hash  # what the cache was built from
    again = NuScenesStore(store.adapter, store.data_root).keyframe_gt(scene)  # read back from the file
    for tok, vm in first.items():
        as_lists = lambda m: [(e.cls, e.points.tolist()) for e in m.elements]  # noqa: E731
        assert as_lists(vm) == as_lists(again[tok])
    path.write_text(json.dumps({**cached, "provenance": {**cached["provenance"], "data_hash": "0" * 12}}))
    with pytest.raises(DataError, match=rf"GT cache {path}: built from .*data hash 000000000000.*"
                                        rf"{store.provenance.data_hash}"):
        NuScenesStore(store.adapter, store.data_root).keyframe_gt(scene)
    path.write_text(json.dumps(cached))
    uncached = NuScenesStore(store.adapter).keyframe_gt(scene)  # no data root: same rounding, nothing written
    for tok, vm in first.items():
        assert all(np.array_equal(a.points, b.points) for a, b in zip(vm.elements, uncached[tok].elements))


def test_ground_lidar_against_the_simulator(ex, store):
    """The RANSAC ground rule on the exported sensor-frame scans against the simulator's is_ground truth."""
    tp = flagged = truth_near = 0
    for trip in store.trips():
        for f, s in zip(trip.frames, ex.store.trip(ex.store.locations()[0].name, trip.token).frames):  # same order
            pts = read_frame_lidar(store.root, f)
            truth = read_array(ex.store.path(s.lidar), ndim=2)[:, 4] > 0.5
            mask = ground_mask(pts, band=store.cfg.ground_band_m, max_range=store.cfg.ground_range_m,
                               inlier=store.cfg.ground_inlier_m)  # fmt: skip
            np.testing.assert_allclose(store.ground_lidar(f), pts[mask, :3], atol=0)
            near = np.hypot(pts[:, 0], pts[:, 1]) < store.cfg.ground_range_m
            tp, flagged, truth_near = tp + (mask & truth).sum(), flagged + mask.sum(), truth_near + (truth & near).sum()
            np.testing.assert_array_equal(ex.store.ground_lidar(s), read_array(ex.store.path(s.lidar))[truth, :3])
    # measured here: 0.999 precision, 0.974 recall; on 40 sweeps of the default world 0.998 and 0.989 (README)
    assert flagged > 100 and tp / flagged > 0.97 and tp / truth_near > 0.9


def test_ground_mask_rule(rng):
    xy = rng.uniform(-25, 25, (3000, 2))
    slope = np.array([0.03, -0.02])  # a 3 % / 2 % tilted road, 5 cm below the ego origin
    ground = np.c_[xy, xy @ slope - 0.05 + rng.normal(0, 0.01, len(xy))]
    car = np.c_[rng.uniform(5, 9, (800, 1)), rng.uniform(-1, 1, (800, 1))]
    car = np.c_[car, car @ slope - 0.05 + rng.uniform(0.3, 1.6, len(car))]  # a car's body above the road
    far = np.c_[rng.uniform(31, 40, (100, 1)), np.zeros((100, 1)), np.zeros((100, 1))]
    pts = np.concatenate([ground, car, far])
    mask = ground_mask(pts)
    inside = np.hypot(xy[:, 0], xy[:, 1]) < 30.0
    assert mask[: len(ground)][inside].mean() > 0.995 and not mask[: len(ground)][~inside].any()
    assert not mask[len(ground) : len(ground) + len(car)].any()
    assert not mask[-len(far) :].any()  # beyond max_range
    assert not ground_mask(pts + [0, 0, 3.0]).any()  # nothing within the band of the ego's ground
    np.testing.assert_array_equal(ground_mask(pts), mask)  # seeded: the same scan gives the same mask
    with pytest.raises(ValueError, match="inlier must be > 0"):
        ground_mask(pts, inlier=0.0)
    with pytest.raises(ValueError, match="points must be"):
        ground_mask(pts[:, :2])


def test_resize_view_keeps_projection(rng):
    h, w = 90, 160
    k = np.array([[120.0, 0.0, 81.3], [0.0, 118.0, 44.7], [0.0, 0.0, 1.0]])
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    seg = np.zeros((h, w), np.uint8)
    seg[:, 100:] = 3  # a class edge at x = 100 px
    img2, seg2, k2 = resize_view(image, seg, k, width=80, crop_top=0.5)
    assert img2.shape == (22, 80, 3) and seg2.shape == (22, 80)  # 45 rows, the top round(22.5) = 23 cut
    rays = np.c_[rng.uniform(-1, 1, (50, 2)), np.ones(50)]
    uv, uv2 = rays @ k.T, rays @ k2.T
    # continuous pixels (centres at k + 0.5): scaled by 80/160 and 45/90, then 23 rows up
    np.testing.assert_allclose(uv2[:, 0], uv[:, 0] * 0.5, atol=1e-12)
    np.testing.assert_allclose(uv2[:, 1], uv[:, 1] * 0.5 - 23, atol=1e-12)
    assert (seg2[:, :50] == 0).all() and (seg2[:, 50:] == 3).all()  # the edge lands at 50 px: no shift
    np.testing.assert_allclose(img2[0, 0], image[46:48, 0:2].reshape(-1, 3).mean(0), atol=1)  # area average
    same = resize_view(image, seg, k)
    assert np.array_equal(same[0], image) and np.array_equal(same[1], seg) and np.array_equal(same[2], k)
    with pytest.raises(ValueError, match="seg must be"):
        resize_view(image, seg[1:], k)
    with pytest.raises(ValueError, match="crop_top"):
        resize_view(image, seg, k, crop_top=1.0)
    with pytest.raises(ValueError, match="recon.crop_top"):
        ReconConfig(crop_top=1.0)
    assert ReconConfig(image_width=0).optimisation_dict() == ReconConfig().optimisation_dict()
    assert ReconConfig(image_width=800).optimisation_dict() != ReconConfig().optimisation_dict()


def test_load_views_use_each_cameras_pose(ex, tmp_path):
    """nuScenes cameras fire at different times: every image is placed at its own ego pose."""
    root = tmp_path / "copy"
    shutil.copytree(ex.root, root)
    tables = root / "v1.0-trainval"
    sds = json.loads((tables / "sample_data.json").read_text())
    late = {sd["ego_pose_token"] for sd in sds if "CAM_BACK__" in sd["filename"]}
    poses = json.loads((tables / "ego_pose.json").read_text())
    for r in poses:
        if r["token"] in late:
            r["translation"][0] += 0.5  # the ego moved 0.5 m by the time CAM_BACK fired
    (tables / "ego_pose.json").write_text(json.dumps(poses))
    st = NuScenesStore.open(NuScenesConfig(dataroot=str(root), train_scenes=str(root / "splits" / "train.txt")))
    loc = st.locations()[0]
    trips = [st.trip(loc.name, t) for t in loc.trips]
    recon, seg = ReconConfig(), SegmenterConfig(kind="label_dir", label_dir=str(root / "labels"))
    seg_dirs = [segment_trip(st, t, seg, recon, tmp_path / "data") for t in trips]
    origin = np.concatenate([t.positions() for t in trips]).mean(0)
    views = load_views(st, trips, seg_dirs, origin, "cpu", width=16, crop_top=0.25)
    assert (views.height, views.width) == (6, 16)  # 32 x 16 -> 16 x 8, top 2 rows cut
    cam_to_world = np.linalg.inv(views.world_to_cam.double().numpy())
    i = 0
    for trip in trips:
        for f in trip.frames:
            for cam in trip.cameras:
                want = f.pose_of(cam.name) @ cam.cam_to_ego
                want[:3, 3] -= origin
                np.testing.assert_allclose(cam_to_world[i], want, atol=1e-5)  # float32 views
                if cam.name == "CAM_BACK":
                    moved = f.pose_of(cam.name)[:3, 3] - f.ego_to_world[:3, 3]
                    np.testing.assert_allclose(moved, [0.5, 0.0, 0.0], atol=1e-9)
                i += 1
    assert i == views.num_views
    lidar = load_lidar(st, trips, origin)  # ground returns of every frame, in the local frame
    truth = []
    for trip in trips:  # the simulator's ground returns in the exported world frame
        for s in ex.store.trip(ex.store.locations()[0].name, trip.token).frames:
            pose = _shifted(s.ego_to_world_true, ex.offset)
            truth.append(ex.store.ground_lidar(s) @ pose[:3, :3].T + pose[:3, 3] - origin)
    dist = cKDTree(np.concatenate(truth)).query(lidar)[0]
    assert len(lidar) > 100 and np.quantile(dist, 0.97) < LIDAR_ATOL_M  # the same points, in the same frame


def test_file_references_stay_inside_the_dataroot(store):
    with pytest.raises(DataError, match=r"filename: file reference '../../etc/passwd' leaves its folder"):
        store.path("../../etc/passwd")
    with pytest.raises(DataError, match=r"sample_data t: file reference '/etc/passwd' leaves its folder"):
        store.adapter._filename({"token": "t", "filename": "/etc/passwd"})
    assert store.adapter._filename({"token": "t", "filename": "samples/CAM_FRONT/x.jpg"}) == "samples/CAM_FRONT/x.jpg"
