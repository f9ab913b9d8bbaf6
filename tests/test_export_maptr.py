"""Pseudo-labels and masks exported as MapTRv2 info files (mapping.labels.export_maptr)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely import affinity

from mapping.conventions import BEV, MAP_CLASS_NAMES, MapClass, pseudo_label_grid
from mapping.data.io import DataError, read_image
from mapping.data.nuscenes.format import matrix_to_quat
from mapping.data.records import MapElement, VectorMap
from mapping.labels.export_maptr import (
    MaptrExportConfig, annotation_from_vectors, canvas_centres, export_pseudo_labels, mask_to_canvas, maptr_from_ego,
    read_info_file, vectors_from_annotation, write_info_file,
)  # fmt: skip
from mapping.labels.post import PseudoLabel
from mapping.labels.store import LabelStore, write_label_store

CFG = MaptrExportConfig()
# nuScenes-like LIDAR_TOP mount: yaw -90 deg (x right, y forward), 1 m ahead of the rear axle
LIDAR_R = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _rot(yaw=0.0, pitch=0.0, roll=0.0):
    cz, sz, cy, sy, cx, sx = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    return (np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
            @ np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]))  # fmt: skip


def _info(token="s0", ego_rot=np.eye(3), ego_t=(0.0, 0.0, 0.0), lidar_rot=LIDAR_R, lidar_t=(1.0, 0.0, 1.84)):
    return {
        "token": token, "scene_token": "scene", "prev": "", "next": "", "frame_idx": 0, "cams": {}, "sweeps": [],
        "can_bus": np.zeros(18), "lidar_path": "x.pcd.bin", "timestamp": 0, "map_location": "boston-seaport",
        "lidar2ego_translation": list(lidar_t), "lidar2ego_rotation": matrix_to_quat(lidar_rot).tolist(),
        "ego2global_translation": list(ego_t), "ego2global_rotation": matrix_to_quat(ego_rot).tolist(),
    }  # fmt: skip


def _quat_yaw(q):
    """The devkit's quaternion_yaw: heading of the rotated x axis."""
    w, x, y, z = q
    v = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z)])
    return np.arctan2(v[1], v[0])


def test_map_frame_matches_maptr_patch(rng):
    """Our ego -> map-frame transform equals MapTR's own patch construction (shapely rotate about
    the lidar2global xy by -yaw(lidar2global), then translate), for tilted, turned poses."""
    for _ in range(20):
        ego_rot = _rot(rng.uniform(-np.pi, np.pi), rng.normal(0, 0.02), rng.normal(0, 0.02))
        lidar_rot = LIDAR_R @ _rot(rng.normal(0, 0.01), rng.normal(0, 0.01), rng.normal(0, 0.01))
        info = _info(ego_rot=ego_rot, ego_t=rng.uniform(0, 2000, 3), lidar_rot=lidar_rot, lidar_t=(0.94, 0.01, 1.84))
        e2g = np.eye(4)
        e2g[:3, :3], e2g[:3, 3] = ego_rot, info["ego2global_translation"]
        l2e = np.eye(4)
        l2e[:3, :3], l2e[:3, 3] = lidar_rot, info["lidar2ego_translation"]
        l2g = e2g @ l2e
        angle = np.degrees(_quat_yaw(matrix_to_quat(l2g[:3, :3])))
        pts_ego = rng.uniform(-30, 30, (10, 2))
        ego_yaw = np.arctan2(e2g[1, 0], e2g[0, 0])
        world = pts_ego @ _rot(ego_yaw)[:2, :2].T + e2g[:2, 3]
        line = affinity.rotate(shapely.LineString(world), -angle, origin=(l2g[0, 3], l2g[1, 3]), use_radians=False)
        line = affinity.affine_transform(line, [1.0, 0.0, 0.0, 1.0, -l2g[0, 3], -l2g[1, 3]])
        m = maptr_from_ego(info)
        # shapely's rotation goes through degrees and trigonometry once more: ~1e-10 m at 2 km
        np.testing.assert_allclose(pts_ego @ m[:2, :2].T + m[:2, 2], np.asarray(line.coords), atol=1e-8)


def test_annotation_clipped_oriented_and_keyed():
    info = _info()
    m = maptr_from_ego(info)  # identity ego pose: map x = -ego y, map y = ego x - 1
    vm = VectorMap((
        MapElement(int(MapClass.DIVIDER), np.array([[-29.5, 2.0], [29.5, 2.0]])),
        MapElement(int(MapClass.PED_CROSSING), np.array([[5.0, -3.0], [8.0, -3.0], [8.0, 3.0], [5.0, 3.0], [5.0, -3.0]])),  # CCW
        MapElement(int(MapClass.BOUNDARY), np.array([[40.0, 5.0], [50.0, 5.0]])),  # beyond the patch
    ))  # fmt: skip
    ann = annotation_from_vectors(vm, m, CFG)
    assert sorted(ann) == sorted(MAP_CLASS_NAMES) and ann["boundary"] == []
    (div,) = ann["divider"]
    np.testing.assert_allclose(div, [[-2.0, -30.0], [-2.0, 28.5]], atol=1e-12)  # cut at the patch's rear edge
    (ped,) = ann["ped_crossing"]
    assert np.array_equal(ped[0], ped[-1]) and not shapely.LinearRing(ped).is_ccw  # MapTR: clockwise exteriors
    np.testing.assert_allclose(sorted(map(tuple, ped[:-1])), sorted([(3.0, 4.0), (3.0, 7.0), (-3.0, 7.0), (-3.0, 4.0)]), atol=1e-12)
    back = vectors_from_annotation(ann, np.linalg.inv(m))
    np.testing.assert_allclose(back.of_class(MapClass.DIVIDER)[0].points, [[-29.0, 2.0], [29.5, 2.0]], atol=1e-12)


def test_mask_canvas_orientation():
    grid = pseudo_label_grid()
    xy = grid.cell_centres_xy()
    mask = (xy[..., 1] > 0) & (xy[..., 0] < 20.0)  # observed: the left half, up to 20 m ahead
    m = maptr_from_ego(_info())
    canvas = mask_to_canvas(mask, grid, m, CFG)
    assert canvas.shape == (1200, 600)  # rows along map y (60 m), columns along map x (30 m)
    x, y = canvas_centres(CFG)
    ego_x, ego_y = y + 1.0, -x
    # the lidar offset (1 m) is a whole number of 5 cm cells, so canvas centres fall on grid centres
    expected = (ego_y > 0) & (ego_x < 20.0) & (ego_x < BEV.x_range[1])
    np.testing.assert_array_equal(canvas, expected)
    assert canvas[0, 0] and not canvas[0, -1]  # row 0 is the rear edge, column 0 the right edge (x = -15)
    with pytest.raises(ValueError, match="mask must be a bool array"):
        mask_to_canvas(mask.astype(np.uint8), grid, m, CFG)


def test_info_file_loads_in_numpy1(tmp_path):
    infos = [_info(), _info("s1")]
    path = tmp_path / "infos.pkl"
    write_info_file(path, infos, {"version": "v1.0-trainval"})
    raw = path.read_bytes()
    assert b"numpy._core" not in raw and b"numpy.core" in raw  # numpy 1.x has no numpy._core
    back, meta = read_info_file(path)
    assert meta == {"version": "v1.0-trainval"} and len(back) == 2
    np.testing.assert_array_equal(back[0]["can_bus"], np.zeros(18))
    assert back[1]["token"] == "s1" and back[0]["lidar2ego_rotation"] == infos[0]["lidar2ego_rotation"]
    (tmp_path / "bad.pkl").write_bytes(b"not a pickle")
    with pytest.raises(DataError, match="bad.pkl: not a readable info pickle"):
        read_info_file(tmp_path / "bad.pkl")
    with pytest.raises(DataError, match="nope.pkl: info file not found"):
        read_info_file(tmp_path / "nope.pkl")


def test_export_pseudo_labels(tmp_path):
    grid = pseudo_label_grid()
    xy = grid.cell_centres_xy()
    vm = VectorMap((MapElement(int(MapClass.DIVIDER), np.array([[0.0, 2.0], [20.0, 2.0]])),))
    labels = {}
    for tok, frac in (("a", 0.2), ("b", 0.6), ("c", 0.9)):
        mask = xy[..., 0] > 30.0 - 60.0 * frac  # the front `frac` of the range observed
        labels[tok] = PseudoLabel(vm, mask, float(mask.mean()))
    store = write_label_store(tmp_path / "labels", "cfg123", labels)
    infos = [_info(t, ego_t=(100.0, 50.0, 0.0)) for t in ("a", "b", "x", "c")]  # "x" has no pseudo-label
    with pytest.raises(DataError, match=r"no pseudo-label for 1 of the 4 train samples \(e.g. \['x'\]\).*allow_missing"):
        export_pseudo_labels(tmp_path / "out", "train", infos, store, MaptrExportConfig(min_coverage=0.5))
    with pytest.raises(DataError, match="labels none of them"):  # e.g. a store made on the synthetic world
        export_pseudo_labels(tmp_path / "out", "train", [_info("y")], store, MaptrExportConfig(allow_missing=True))
    path = export_pseudo_labels(tmp_path / "out", "train", infos, store, MaptrExportConfig(min_coverage=0.5, allow_missing=True))
    assert path.name == "nuscenes_map_infos_temporal_train.pkl"
    out, meta = read_info_file(path)
    assert [i["token"] for i in out] == ["b", "c"]  # order kept, "a" below the coverage, "x" unlabelled
    assert meta["pseudo_labels"]["config_hash"] == "cfg123" and meta["pseudo_labels"]["unlabelled"] == 1
    for info in out:
        assert info["pseudo_coverage"] == pytest.approx(labels[info["token"]].coverage)
        assert set(info) >= set(infos[0]) | {"annotation", "pseudo_mask_path"}
        np.testing.assert_allclose(info["annotation"]["divider"][0], [[-2.0, -1.0], [-2.0, 19.0]], atol=1e-9)
        mask = read_image(path.parent / info["pseudo_mask_path"], rgb=False)
        want = mask_to_canvas(store.read(info["token"]).mask, store.grid, maptr_from_ego(info), MaptrExportConfig())
        np.testing.assert_array_equal(mask > 0, want)
        assert set(np.unique(mask)) <= {0, 255}
    assert isinstance(LabelStore.open(tmp_path / "labels"), LabelStore)


def test_config_checks():
    with pytest.raises(ValueError, match="point_cloud_range"):
        MaptrExportConfig(point_cloud_range=(0.0, 1.0))
    with pytest.raises(ValueError, match="min_coverage"):
        MaptrExportConfig(min_coverage=1.5)
    assert MaptrExportConfig(info_prefix="pl").info_name("val") == "pl_map_infos_temporal_val.pkl"


# ----------------------------------------------------------------------------- through the devkit


@pytest.fixture(scope="module")
def nusc_set(tmp_path_factory):
    pytest.importorskip("nuscenes.nuscenes", reason="nuscenes-devkit extra not installed")
    from _nuscenes_fixtures import export_tiny
    from mapping.data.nuscenes.adapter import NuScenesAdapter, NuScenesConfig

    ex = export_tiny(tmp_path_factory.mktemp("nusc"))
    return ex, NuScenesAdapter(NuScenesConfig(dataroot=str(ex.root)))


def test_infos_from_devkit_and_gt_paths_agree(nusc_set, tmp_path):
    """Base infos built through the devkit; a pseudo-label equal to the ego-frame GT, exported,
    lands on the GT that MapTR's rules give directly in the map frame."""
    from _nuscenes_fixtures import dense
    from mapping.labels.export_maptr import export_gt, maptr_infos
    from mapping.data.nuscenes.maps import BOUNDARY_INSET_M

    ex, ad = nusc_set
    cfg = MaptrExportConfig(data_prefix=str(ad.root))
    infos = maptr_infos(ad, ad.scene_names(), cfg)
    assert len(infos) == sum(len(t.keyframes) for t in ex.store.trips())
    compared = 0
    for info in infos:
        trip = ad.trip([n for n in ad.scene_names() if ad.scene(n)["token"] == info["scene_token"]][0])
        frame = [f for f in trip.keyframes if f.token == info["token"]][0]
        assert info["frame_idx"] == trip.keyframes.index(frame)
        assert (ad.root / info["lidar_path"][len(str(ad.root)) + 1 :]).is_file()
        for cam in trip.cameras:  # synthetic sensors fire together: sensor2lidar = lidar_to_ego^-1 cam_to_ego
            s2l = np.linalg.inv(frame.lidar_to_ego) @ cam.cam_to_ego
            np.testing.assert_allclose(info["cams"][cam.name]["sensor2lidar_rotation"], s2l[:3, :3], atol=1e-12)
            np.testing.assert_allclose(info["cams"][cam.name]["sensor2lidar_translation"], s2l[:3, 3], atol=1e-12)
            np.testing.assert_allclose(info["cams"][cam.name]["cam_intrinsic"], cam.intrinsics, atol=1e-12)
        gt_ego = ad.gt_in_ego(trip.location, frame.ego_to_world)
        m = maptr_from_ego(info)
        pseudo = annotation_from_vectors(gt_ego, m, cfg)
        # compare away from the edges of both ranges (the ego BEV range moved into the map frame
        # and MapTR's patch): each cuts elements there, and boundaries 0.2 m inside
        ego_box = affinity.affine_transform(shapely.box(-30.0, -15.0, 30.0, 15.0), [m[0, 0], m[0, 1], m[1, 0], m[1, 1], m[0, 2], m[1, 2]])
        region = ego_box.intersection(shapely.box(-15.0, -30.0, 15.0, 30.0)).buffer(-(BOUNDARY_INSET_M + 1e-3))

        def inner(pts):
            return shapely.contains_xy(region, pts[:, 0], pts[:, 1])

        for name in MAP_CLASS_NAMES:
            a, b = pseudo[name], info["annotation"][name]
            for src, dst in ((a, b), (b, a)):
                pts = np.concatenate([dense(p) for p in src]) if src else np.zeros((0, 2))
                pts = pts[inner(pts)]
                compared += len(pts)
                if len(pts):
                    lines = shapely.MultiLineString([p for p in dst])
                    # same geometry, two frame chains: float64 rounding only (see test_nuscenes.GT_ATOL_M)
                    assert max(lines.distance(shapely.Point(p)) for p in pts) < 1e-6, (info["token"], name)
        for ring in info["annotation"]["ped_crossing"]:
            assert np.array_equal(ring[0], ring[-1]) and not shapely.LinearRing(ring).is_ccw
    assert compared > 500
    path = export_gt(tmp_path, "val", ad, ad.scene_names(), cfg)
    back, meta = read_info_file(path)
    assert [i["token"] for i in back] == [i["token"] for i in infos] and meta["version"] == ad.cfg.version
    assert [len(i["sweeps"]) for i in back if i["prev"]] and all(len(i["sweeps"]) <= cfg.max_sweeps for i in back)
