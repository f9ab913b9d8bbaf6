"""The nuScenes adapter on a nuScenes-format set exported from the tiny synthetic world,
read back through nuscenes-devkit and compared with the synthetic truth."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import shapely

pytest.importorskip("nuscenes.nuscenes", reason="nuscenes-devkit extra not installed")

from _nuscenes_fixtures import export_tiny, gt_gaps  # noqa: E402
from engine.recon.field import group_trips  # noqa: E402
from mapping.conventions import BEV, MapClass  # noqa: E402
from mapping.data.io import DataError, read_array  # noqa: E402
from mapping.data.lidar import read_frame_lidar  # noqa: E402
from mapping.data.nuscenes.adapter import NuScenesAdapter, NuScenesConfig  # noqa: E402
from mapping.data.nuscenes.format import matrix_to_quat, pose_matrix, quat_to_matrix, read_scene_list  # noqa: E402
from mapping.data.store import read_trip_json, write_trip_json  # noqa: E402
from mapping.data.synthetic import gt_in_ego  # noqa: E402

# Poses and calibration pass through quaternions and JSON: matrix -> quaternion -> matrix
# is exact to a few float64 ulps (~1e-15) and JSON floats round-trip exactly.
POSE_ATOL = 1e-12
# GT on both sides is computed from the same float64 geometry; they differ only by the
# whole-metre offset of the exported frame (rounding ~1e-14 m) and the pose round trip
# (~1e-15 rad over <= 35 m). 1e-6 m keeps eight orders of margin and is still ~1e4 times
# smaller than any frame, axis or clipping mistake would show.
GT_ATOL_M = 1e-6
LIDAR_ATOL_M = 1e-4  # float32 sensor-frame storage of points up to ~50 m: ~5e-6 m per coordinate and transform


@pytest.fixture(scope="module")
def ex(tmp_path_factory):
    return export_tiny(tmp_path_factory.mktemp("nusc"))


def _adapter(ex, **kw) -> NuScenesAdapter:
    return NuScenesAdapter(NuScenesConfig(dataroot=str(ex.root), train_scenes=str(ex.root / "splits" / "train.txt"), **kw))


@pytest.fixture(scope="module")
def adapter(ex):
    return _adapter(ex)


def _shifted(pose, offset):
    out = pose.copy()
    out[:2, 3] += offset
    return out


def test_quaternions_round_trip(rng):
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        r = quat_to_matrix(q)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(r)), r, atol=1e-14)
        np.testing.assert_allclose(np.abs(matrix_to_quat(r) @ q), 1.0, atol=1e-14)  # same rotation up to sign
    for r in (np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):  # w = 0 branches
        np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(r)), r, atol=1e-14)


def test_trips_round_trip(ex, adapter):
    trips = {t.token: t for t in ex.store.trips()}
    got = adapter.trips()
    assert sorted(t.token for t in got) == sorted(trips)
    for trip in got:
        syn = trips[trip.token]
        assert trip.location == "boston-seaport" and trip.time_of_day == syn.time_of_day
        assert [c.name for c in trip.cameras] == [c.name for c in syn.cameras]
        for c, s in zip(trip.cameras, syn.cameras):
            np.testing.assert_allclose(c.cam_to_ego, s.cam_to_ego, atol=POSE_ATOL)
            np.testing.assert_allclose(c.intrinsics, s.intrinsics, atol=POSE_ATOL)
            assert (c.width, c.height) == (s.width, s.height)
        assert len(trip.frames) == len(syn.frames)
        for f, s in zip(trip.frames, syn.frames):
            assert f.is_keyframe == s.is_keyframe and abs(f.timestamp - s.timestamp) < 1e-9
            np.testing.assert_allclose(f.ego_to_world, _shifted(s.ego_to_world_true, ex.offset), atol=POSE_ATOL)
            assert f.sensor_poses == {}  # every sensor of a synthetic frame fires at once
            for cam in trip.cameras:  # images are byte copies
                assert (adapter.path(f.images[cam.name])).read_bytes() == ex.store.path(s.images[cam.name]).read_bytes()
            pts, truth = read_frame_lidar(adapter.root, f), read_array(ex.store.path(s.lidar), ndim=2)
            np.testing.assert_allclose(pts[:, :3], truth[:, :3], atol=LIDAR_ATOL_M)
            np.testing.assert_array_equal(pts[:, 3], truth[:, 3])
            assert set(np.unique(pts[:, 4])) <= set(range(ex.cfg.rig.lidar.beams))
        keys = [f.token for f in trip.keyframes]
        assert [ex.manifest["samples"][k] for k in keys] == [f.token for f in syn.keyframes]


def test_lidar_frame_is_nuscenes_like(ex, adapter):
    f = adapter.trips()[0].frames[0]
    # LIDAR_TOP: x right, y forward: the sensor's x axis is the ego's -y
    np.testing.assert_allclose(f.lidar_to_ego[:3, 0], [0.0, -1.0, 0.0], atol=1e-12)
    raw = np.fromfile(adapter.path(f.lidar), dtype=np.float32).reshape(-1, 5)
    ego = read_frame_lidar(adapter.root, f)
    t = f.lidar_to_ego[:3, 3]
    np.testing.assert_allclose(ego[:, 0], raw[:, 1] + t[0], atol=LIDAR_ATOL_M)
    np.testing.assert_allclose(ego[:, 1], -raw[:, 0] + t[1], atol=LIDAR_ATOL_M)


def test_gt_matches_synthetic(ex, adapter):
    compared = 0
    for s in adapter.samples():
        _, frame = ex.synthetic_frame(s.token)
        truth = gt_in_ego(ex.location, frame.ego_to_world_true)
        gaps, n = gt_gaps(ex, s.token, s.map_ego)
        for cls, (off, missing) in gaps.items():
            assert off < GT_ATOL_M, (s.token, cls, "adapter element off the synthetic GT")
            assert missing < GT_ATOL_M, (s.token, cls, "synthetic GT element missing")
        compared += n
        for e in s.map_ego.of_class(MapClass.PED_CROSSING):
            assert np.array_equal(e.points[0], e.points[-1]) and shapely.LinearRing(e.points).is_ccw
        areas = lambda vm: sorted(shapely.Polygon(e.points).area for e in vm.of_class(MapClass.PED_CROSSING))  # noqa: E731
        np.testing.assert_allclose(areas(s.map_ego), areas(truth), atol=1e-6)
        assert all(BEV.contains(e.points).all() for e in s.map_ego.elements)
    assert compared > 20  # the comparison saw real content


def test_samples_and_groups(ex, adapter):
    samples = adapter.samples("train")
    assert len(samples) == sum(len(t.keyframes) for t in ex.store.trips())
    s = samples[0]
    assert s.trip in ex.manifest["scenes"] and s.location == "boston-seaport"
    assert set(s.images) == {c.name for c in s.cameras}
    trips = ex.store.trips()
    expected = group_trips({t.token: t.positions() for t in trips}, {t.token: "train" for t in trips}, 20.0, 50)
    assert sorted(map(sorted, adapter.trip_groups())) == sorted(map(sorted, expected))
    close = _adapter(ex, group_distance_m=200.0)  # everything in one 60 m location is within 200 m
    assert close.trip_groups() == [sorted(t.token for t in trips)]
    assert adapter.trip_groups("val") == [] and adapter.samples("val") == ()


def test_keyframes_only(ex):
    ad = _adapter(ex, sweeps=False)
    for trip in ad.trips():
        assert all(f.is_keyframe for f in trip.frames) and len(trip.frames) == len(trip.keyframes) == 2


def _copy(ex, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(ex.root, root)
    return root


def _edit_table(root, name, fn):
    path = root / "v1.0-trainval" / f"{name}.json"
    rows = json.loads(path.read_text())
    fn(rows)
    path.write_text(json.dumps(rows))


def test_asynchronous_cameras(ex, tmp_path):
    """nuScenes cameras fire at different times with their own ego poses: frames group them by
    time, keep their poses and move Sample cameras into the keyframe's ego frame."""
    root = _copy(ex, tmp_path)
    ego_pose = {r["token"]: r for r in json.loads((root / "v1.0-trainval" / "ego_pose.json").read_text())}
    sds = json.loads((root / "v1.0-trainval" / "sample_data.json").read_text())
    late = {sd["ego_pose_token"] for sd in sds if "CAM_BACK__" in sd["filename"]}
    gone = {sd["token"] for sd in sds if "CAM_FRONT_LEFT__" in sd["filename"] and not sd["is_key_frame"]}

    def edit_sd(rows):
        for sd in rows:
            if sd["ego_pose_token"] in late:
                sd["timestamp"] += 30_000  # 30 ms after the reference: still the same frame
            if sd["token"] in gone:
                sd["timestamp"] += 100_000  # 100 ms: beyond max_camera_offset_s, left out of its frame

    def edit_pose(rows):
        for r in rows:
            if r["token"] in late:
                r["translation"][0] += 0.3  # the ego moved 0.3 m by then

    _edit_table(root, "sample_data", edit_sd)
    _edit_table(root, "ego_pose", edit_pose)
    ad = NuScenesAdapter(NuScenesConfig(dataroot=str(root)))
    trip = ad.trip(ad.scene_names()[0])
    for f in trip.frames:
        assert set(f.sensor_poses) == {"CAM_BACK"}
        np.testing.assert_allclose(f.pose_of("CAM_BACK")[:3, 3] - f.ego_to_world[:3, 3], [0.3, 0, 0], atol=1e-9)
        assert ("CAM_FRONT_LEFT" in f.images) == f.is_keyframe
    s = [s for s in ad.samples() if s.trip == trip.token][0]
    f = trip.keyframes[0]
    cam, moved = trip.camera("CAM_BACK"), [c for c in s.cameras if c.name == "CAM_BACK"][0]
    np.testing.assert_allclose(s.ego_to_world @ moved.cam_to_ego, f.pose_of("CAM_BACK") @ cam.cam_to_ego, atol=1e-12)
    assert ego_pose  # the edit touched existing poses
    write_trip_json(tmp_path, trip)  # the project's store keeps per-sensor poses and the LiDAR calibration
    back = read_trip_json(tmp_path / "trip.json", prefix="nusc")
    for a, b in zip(trip.frames, back.frames):
        assert set(a.sensor_poses) == set(b.sensor_poses) and b.lidar == f"nusc/{a.lidar}"
        np.testing.assert_array_equal(a.pose_of("CAM_BACK"), b.pose_of("CAM_BACK"))
        np.testing.assert_array_equal(a.lidar_to_ego, b.lidar_to_ego)


def test_split_files(ex, tmp_path):
    names = [t.token for t in ex.store.trips()]
    (tmp_path / "train.txt").write_text(f"# Lilja et al. style list\n{names[0]}\n\nscene-9999  # not in this set\n")
    (tmp_path / "val.txt").write_text(f"{names[1]}\n")
    lists = {"train_scenes": str(tmp_path / "train.txt"), "val_scenes": str(tmp_path / "val.txt")}
    ad = NuScenesAdapter(NuScenesConfig(dataroot=str(ex.root), **lists))
    assert ad.scene_names("train") == (names[0],) and ad.scene_names("val") == (names[1],)
    assert [t.token for t in ad.trips("val")] == [names[1]]
    assert sorted(map(sorted, ad.trip_groups())) == [[names[0]], [names[1]]]  # splits never share a group
    assert read_scene_list(tmp_path / "train.txt") == (names[0], "scene-9999")
    (tmp_path / "val.txt").write_text(f"{names[1]}\n{names[0]}\n")
    with pytest.raises(DataError, match=f"{names[0]}.*train.*val"):
        NuScenesAdapter(NuScenesConfig(dataroot=str(ex.root), **lists)).scene_names("train")
    with pytest.raises(DataError, match="nope.txt: scene list not found"):
        NuScenesAdapter(NuScenesConfig(dataroot=str(ex.root), train_scenes=str(tmp_path / "nope.txt"))).scene_names("train")
    (tmp_path / "bad.txt").write_text("scene-1 scene-2\n")
    with pytest.raises(DataError, match="bad.txt:1"):
        read_scene_list(tmp_path / "bad.txt")


def test_errors(ex, tmp_path):
    with pytest.raises(DataError, match="no nuScenes tables"):
        NuScenesAdapter(NuScenesConfig(dataroot=str(tmp_path), version="v1.0-mini"))
    with pytest.raises(ValueError, match="reference_camera"):
        NuScenesConfig(cameras=("CAM_BACK",))
    root = _copy(ex, tmp_path)
    shutil.rmtree(root / "maps" / "expansion")
    (root / "maps" / "expansion").mkdir()
    ad = NuScenesAdapter(NuScenesConfig(dataroot=str(root)))
    with pytest.raises(DataError, match="boston-seaport.json: map expansion"):
        ad.samples()
    with pytest.raises(KeyError, match="no scene 'scene-0001'"):
        ad.trip("scene-0001")


def test_pose_matrix_checks():
    with pytest.raises(ValueError, match="translation"):
        pose_matrix([0, 0], [1, 0, 0, 0])
    with pytest.raises(ValueError, match="quaternion"):
        pose_matrix([0, 0, 0], [0, 0, 0, 0])
