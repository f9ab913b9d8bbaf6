"""Training targets, augmentation, dataset and collate on hand-made inputs and a tiny store-format world."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mapping.conventions import MapClass, RoadClass, model_bev_grid, normalize_points
from mapping.data.io import DataError
from mapping.data.records import MapElement, VectorMap
from mapping.data.store import WorldStore
from mapping.labels.store import LabelStore
from mapping.model.view_transform import DepthBins
from mapping.train import augment as aug
from mapping.train.camera_targets import depth_targets, project_to_input, pv_targets_from_labels, pv_targets_projected
from mapping.train.config import AugmentConfig, DataConfig
from mapping.train.dataset import MapDataset, TargetSpec, collate, keyframes
from mapping.train.targets import element_targets, rasterize_bev_seg, resample_mask
from tests._train_fixtures import CAM_HW, camera, write_tiny_labels, write_tiny_world

SPEC = TargetSpec(feature_stride=8, size_divisor=32, bev_grid=model_bev_grid(0.6), depth_bins=DepthBins(1.0, 35.0, 2.0))


# ---------------------------------------------------------------- BEV targets


def test_element_targets_normalised_and_closed():
    ring = np.array([[8.0, -5.0], [12.0, -5.0], [12.0, 5.0], [8.0, 5.0]])  # stored open: gets closed
    vmap = VectorMap((MapElement(0, np.array([[-30.0, -15.0], [30.0, 15.0]])), MapElement(1, ring)))
    classes, pts = element_targets(vmap, 20)
    assert classes.tolist() == [0, 1] and pts.shape == (2, 20, 2) and pts.dtype == np.float32
    np.testing.assert_allclose(pts[0, [0, -1]], [[0.0, 0.0], [1.0, 1.0]], atol=1e-7)
    assert np.array_equal(pts[1, 0], pts[1, -1])  # exactly closed (permutations_torch needs it)
    np.testing.assert_allclose(pts[1, 0], normalize_points(ring[0]), atol=1e-7)


def test_bev_seg_raster_cells():
    grid = model_bev_grid(0.6)  # 100 x 50
    vmap = VectorMap((MapElement(2, np.array([[-30.0, 0.3], [30.0, 0.3]])),))  # y = 0.3: column centre 24.5
    seg = rasterize_bev_seg(vmap, grid, 0.6)
    assert seg.shape == (3, 100, 50)
    assert seg[0].sum() == 0 and seg[1].sum() == 0
    cols = np.flatnonzero(seg[2].any(0))
    assert cols.tolist() == [24] and seg[2, :, 24].sum() >= 99  # one cell wide along the whole range


def test_resample_mask_front_half():
    mask = np.zeros((1200, 600), bool)
    mask[:600] = True  # x > 0 observed
    small = resample_mask(mask, (256, 128))
    assert small[:128].all() and not small[128:].any()
    with pytest.raises(ValueError, match="bool"):
        resample_mask(mask.astype(np.uint8), (256, 128))


# ---------------------------------------------------------------- camera targets


def test_pv_targets_from_labels_cells():
    road = np.full((16, 32), RoadClass.MASK, np.uint8)
    road[8:, :] = RoadClass.ROAD
    road[8:, :4] = RoadClass.OUTSIDE  # boundary: outside pixels next to road, at columns 3
    road[12, 20] = RoadClass.LANE_MARKING
    road[9, 9] = RoadClass.CROSSWALK
    t, v = pv_targets_from_labels(road, (2, 4), 8)
    assert t.shape == (3, 2, 4) and v.tolist() == [[False] * 4, [True] * 4]  # top row all mask
    assert np.argwhere(t[0]).tolist() == [[1, 2]]
    assert np.argwhere(t[1]).tolist() == [[1, 1]]
    assert np.argwhere(t[2]).tolist() == [[1, 0]]


def test_depth_target_on_the_optical_axis():
    cam = camera("CAM_FRONT", 0.0)
    point = np.array([[11.0, 0.0, 1.6]])  # 10 m in front of the camera (at x = 1), on its axis
    img_aug = np.diag([2.0, 2.0, 1.0])  # input image twice the stored size: (64, 128)
    d = depth_targets(point, cam.intrinsics, cam.cam_to_ego, img_aug, (64, 128), (8, 16), 8, DepthBins(1.0, 35.0, 2.0))
    assert np.argwhere(d >= 0).tolist() == [[4, 8]]  # principal point (64, 32) in the input -> cell (4, 8)
    assert d[4, 8] == 4  # camera z 10 m: bin floor((10 - 1) / 2)
    behind = depth_targets(-point, cam.intrinsics, cam.cam_to_ego, np.eye(3), CAM_HW, (4, 8), 8, DepthBins(1.0, 35.0, 2.0))
    assert (behind == -1).all()


def test_projected_pv_line_ahead_is_below_the_horizon():
    cam = camera("CAM_FRONT", 0.0)
    vmap = VectorMap((MapElement(MapClass.DIVIDER, np.array([[3.0, 0.0], [40.0, 0.0]])),))
    t, v = pv_targets_projected(vmap, cam.intrinsics, cam.cam_to_ego, np.eye(3), CAM_HW, (4, 8), 8, 0.2)
    assert v.all() and t[1:].sum() == 0
    cells = np.argwhere(t[0])
    assert set(cells[:, 0]) <= {2, 3} and set(cells[:, 1]) <= {3, 4}  # lower half, centre columns
    rear = camera("CAM_BACK", math.pi)
    t_rear, _ = pv_targets_projected(vmap, rear.intrinsics, rear.cam_to_ego, np.eye(3), CAM_HW, (4, 8), 8, 0.2)
    assert t_rear.sum() == 0  # entirely behind the rear camera


def test_label_warp_follows_img_aug(rng):
    cam = camera("CAM_FRONT", 0.0, (48, 96))
    point = np.array([[9.0, -1.5, 0.0]])
    pix, _ = project_to_input(point, cam.intrinsics, cam.cam_to_ego, np.eye(3))
    labels = np.zeros((48, 96), np.uint8)
    r, c = int(pix[0, 1]), int(pix[0, 0])
    labels[r - 1 : r + 2, c - 1 : c + 2] = 7
    cfg = AugmentConfig(resize_jitter=0.3)
    for _ in range(5):
        img_aug, size = aug.geometric_aug(96, 48, 0.5, cfg, rng)
        assert size == (48, 24)
        warped = aug.warp_labels(labels, img_aug, size, fill=0)
        new, _ = project_to_input(point, cam.intrinsics, cam.cam_to_ego, img_aug)
        u, w = new[0]
        if 1 <= u < size[0] - 1 and 1 <= w < size[1] - 1:
            assert warped[int(w), int(u)] == 7  # the blob is where the projection says


def test_photometric_off_and_on(rng):
    img = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
    assert np.array_equal(aug.photometric(img, AugmentConfig(photometric_prob=0.0), rng), img)
    out = aug.photometric(img, AugmentConfig(photometric_prob=1.0), rng)
    assert out.dtype == np.uint8 and out.shape == img.shape and not np.array_equal(out, img)


# ---------------------------------------------------------------- dataset


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> WorldStore:
    return WorldStore.open(write_tiny_world(tmp_path_factory.mktemp("world")))


def test_dataset_items_and_collate(world):
    frames = keyframes(world, "train")
    assert len(frames) == 4 and set(frames[0].labels) == {"CAM_FRONT", "CAM_BACK"}
    ds = MapDataset(world.root, frames, DataConfig(pv_targets="labels", image_scale=0.5), SPEC)
    batch = collate([ds[0], ds[1]])
    assert batch.images.shape == (2, 2, 3, 16, 32) and 0 <= float(batch.images.min()) and float(batch.images.max()) <= 1
    torch.testing.assert_close(batch.img_aug[0, 0], torch.diag(torch.tensor([0.5, 0.5, 1.0])))
    assert batch.pv_seg.shape == (2, 2, 3, 4, 4)  # 16 x 32 input padded to 32 x 32, stride 8
    assert not batch.pv_valid[:, :, 2:].any()  # cells of the padding
    assert batch.bev_seg.shape == (2, 3, 100, 50) and batch.bev_mask.shape == (2, 256, 128) and batch.bev_mask.all()
    assert batch.label_classes.tolist() == [[0, 0, 2, 1]] * 2 and float(batch.coverage.min()) == 1.0
    small = collate([ds[0], {**ds[1], "label_classes": ds[1]["label_classes"][:2], "label_points": ds[1]["label_points"][:2]}])
    assert small.label_classes[1].tolist() == [0, 0, -1, -1]
    classes, points = small.labels(1)
    assert classes.tolist() == [0, 0] and points.shape == (2, 20, 2)


def test_augmentation_is_seeded_by_epoch_and_index(world):
    frames = keyframes(world, "train")
    cfg = DataConfig(augment=AugmentConfig(resize_jitter=0.2, photometric_prob=1.0))
    ds = MapDataset(world.root, frames, cfg, SPEC, seed=3)
    a, b = ds[1], ds[1]
    assert np.array_equal(a["images"], b["images"]) and np.array_equal(a["img_aug"], b["img_aug"])
    ds.set_epoch(1)
    assert not np.array_equal(ds[1]["img_aug"], a["img_aug"])
    val = MapDataset(world.root, frames, cfg, SPEC, train=False)
    np.testing.assert_array_equal(val[1]["img_aug"][0], np.eye(3, dtype=np.float32))  # no augmentation


def test_pseudo_targets_filtered_by_coverage(world, tmp_path):
    frames = keyframes(world, "train")
    tokens = [k.sample.token for k in frames]
    store = LabelStore.open(write_tiny_labels(tmp_path / "labels", tokens, [0.9, 0.6, 0.3, 0.5]))
    cfg = DataConfig(targets="pseudo", label_store=str(store.root), min_coverage=0.5)
    ds = MapDataset(world.root, frames, cfg, SPEC, label_store=store)
    assert ds.tokens == (tokens[0], tokens[1], tokens[3])  # 0.3 < tau_m dropped
    item = ds[1]
    assert item["coverage"] == pytest.approx(0.6)
    assert item["bev_mask"][: int(0.6 * 256) - 1].all() and not item["bev_mask"][int(0.6 * 256) + 1 :].any()
    assert item["bev_seg_valid"][:59].all() and not item["bev_seg_valid"][61:].any()
    with pytest.raises(ValueError, match="coverage >= 0.95"):
        MapDataset(world.root, frames, DataConfig(targets="pseudo", label_store="x", min_coverage=0.95), SPEC, label_store=store)


def test_dataset_errors_name_the_problem(world, tmp_path):
    frames = keyframes(world, "train")
    with pytest.raises(ValueError, match="needs a segmenter"):
        MapDataset(world.root, frames, DataConfig(pv_targets="labels", pv_labels="segmenter"), SPEC)
    bad = MapDataset(tmp_path, frames, DataConfig(), SPEC)  # wrong root: the image is not there
    with pytest.raises(DataError, match="trip0_kf0.npy: array file not found"):
        bad[0]
    with pytest.raises(ValueError, match="data.targets"):
        DataConfig(targets="labels")
    with pytest.raises(ValueError, match="label_store"):
        DataConfig(targets="pseudo")


def test_pv_targets_from_cached_segmentations(world, tmp_path):
    from mapping.data.io import write_image

    frames = keyframes(world, "train")
    road = np.full(CAM_HW, RoadClass.ROAD, np.uint8)
    road[:8] = RoadClass.MASK
    road[20, 40] = RoadClass.CROSSWALK
    for k in frames:
        for cam in ("CAM_FRONT", "CAM_BACK"):
            write_image(tmp_path / "trip0" / cam / f"{k.sample.token}.png", road)
    cfg = DataConfig(pv_targets="labels", pv_labels="segmenter")
    ds = MapDataset(world.root, frames, cfg, SPEC, segmentations={"trip0": tmp_path / "trip0"})
    item = ds[0]
    assert np.argwhere(item["pv_seg"][0, 1]).tolist() == [[2, 5]]  # the crosswalk pixel's cell, stride 8
    assert item["pv_seg"][:, 0].sum() == 0 and item["pv_seg"][:, 2].sum() == 0
    assert not item["pv_valid"][0, 0].any() and item["pv_valid"][0, 1:].all()  # rows 0-7 masked


# ---------------------------------------------------------------- device data path


def _trim(batch):
    """Labels without padding columns past the batch's largest count (the loader pads to the batch's)."""
    g = int((batch.label_classes >= 0).sum(1).max())
    return batch.label_classes[:, :g], batch.label_points[:, :g]


@pytest.mark.parametrize("photometric_prob", [0.0, 0.5, 1.0])
def test_device_data_path_equals_the_loader_path(world, tmp_path, photometric_prob):
    from mapping.train import ddp
    from mapping.train.dataset import collate
    from mapping.train.device_data import DeviceData

    frames = keyframes(world, "train")
    tokens = [k.sample.token for k in frames]
    store = LabelStore.open(write_tiny_labels(tmp_path / "labels", tokens, [0.9, 0.6, 0.3, 0.5]))
    cfg = DataConfig(targets="pseudo", label_store=str(store.root), pv_targets="labels",
                     augment=AugmentConfig(photometric_prob=photometric_prob))  # fmt: skip
    ds = MapDataset(world.root, frames, cfg, SPEC, label_store=store, seed=7)
    loader, sampler = ddp.train_loader(ds, 3, ddp.DistContext(), 7, collate)
    device = DeviceData(ds, 3, sampler, "cpu")
    assert len(device) == len(loader) == 2
    for epoch in (0, 1):
        sampler.set_epoch(epoch)
        ds.set_epoch(epoch)
        for ref, got in zip(loader, device, strict=True):
            assert got.tokens == ref.tokens
            diff = (got.images - ref.images).abs()
            assert float(diff.max()) <= 1.0 / 255 + 1e-6  # a pixel may round to the other uint8 level
            assert float((diff > 1e-6).float().mean()) < 1e-3
            for name in ("intrinsics", "cam_to_ego", "img_aug", "bev_seg", "bev_seg_valid", "bev_mask", "pv_seg",
                         "pv_valid", "depth", "coverage"):  # fmt: skip
                a, b = getattr(got, name), getattr(ref, name)
                assert a.dtype == b.dtype and torch.equal(a, b), name
            for a, b in zip(_trim(got), _trim(ref)):
                assert torch.equal(a, b)
            assert got.label_classes.shape[1] == 4  # padded to the set's largest count: static shapes
    if photometric_prob > 0:  # the augmentation really ran, and differs between epochs
        ds.set_epoch(0)
        a = device.batch([0, 1, 2]).images
        ds.set_epoch(1)
        assert not torch.equal(a, device.batch([0, 1, 2]).images)
