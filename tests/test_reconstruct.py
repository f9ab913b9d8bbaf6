"""The reconstruction stage on the tiny simulated world: segmentation cache, groups, BEV renders, scores."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

import mapping.labels.reconstruct as stage
import mapping.labels.segment_cache as seg_cache
from engine.recon.config import ReconConfig
from mapping.configs import register_configs, to_dataclass
from mapping.conventions import PSEUDO_LABEL_PAD_PX, RoadClass, pseudo_label_grid
from mapping.data.simulate import simulate_world
from mapping.data.synthetic import WorldConfig, build_location
from mapping.eval.recon import score_group
from mapping.semantics.segmenters import SegmenterConfig

CONF = str(Path(__file__).resolve().parents[1] / "conf")
register_configs()


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # warp's CPU kernels are serial; a second torch thread only contends
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    # 64 x 32 px cameras: coarse, but paint within ~8 m still covers pixels
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["world=tiny", "recon=tiny", "world.rig.image_width=64",
                                           "world.rig.image_height=32"])
    root = tmp_path_factory.mktemp("data")
    wcfg = to_dataclass(cfg.world, WorldConfig)
    store = simulate_world(wcfg, root, device="cpu", progress=False)
    return store, root, to_dataclass(cfg.recon, ReconConfig), to_dataclass(cfg.segmenter, SegmenterConfig), wcfg


@pytest.fixture(scope="module")
def single(world):
    store, root, rc, seg, _ = world
    group = stage.plan_groups(store, rc)[0]
    return group, stage.reconstruct_group(store, group, rc, seg, root, progress=False)


def test_segmentation_cache_is_keyed_and_reused(world, monkeypatch):
    store, root, rc, seg, _ = world
    trip = store.trips()[0]
    folder = seg_cache.segment_trip(store, trip, seg, rc, root)
    assert len(list(folder.glob("*/*.png"))) == len(trip.frames) * len(trip.cameras)
    frame, back = trip.frames[0], trip.camera("CAM_BACK")
    cached = seg_cache.read_segmentation(folder, frame.token, "CAM_BACK")
    direct = seg_cache.segment_image(store, trip, frame, back, seg_cache.make_segmenter(seg), rc)
    np.testing.assert_array_equal(cached, direct)
    rows = int(round(rc.rear_mask_fraction * back.height))
    assert (cached[-rows:] == RoadClass.MASK).all() and cached.max() <= max(RoadClass)
    front = seg_cache.read_segmentation(folder, frame.token, "CAM_FRONT")
    assert (front[-rows:] != RoadClass.MASK).any()  # only the rear camera loses its bottom rows

    def boom(*a, **k):
        raise AssertionError("segmenter ran again")

    monkeypatch.setattr(seg_cache, "make_segmenter", boom)
    assert seg_cache.segment_trip(store, trip, seg, rc, root) == folder
    other = seg_cache.segmentation_root(store, dataclasses.replace(seg, strength=0.2), rc, root)
    assert other != folder.parents[1]
    assert seg_cache.remap_params(rc, "CAM_FRONT", 400) == (5, 0.0)  # 10 px at 800 px width, scaled


def test_plan_groups(world):
    store, _, rc, _, _ = world
    singles = stage.plan_groups(store, rc)
    assert [g.trips for g in singles] == [(t,) for t in store.locations()[0].trips]
    assert len(stage.plan_groups(store, dataclasses.replace(rc, multi_trip=True))) == 2  # trips ~36 m apart
    multi = stage.plan_groups(store, dataclasses.replace(rc, multi_trip=True, group_distance=40.0))
    assert len(multi) == 1 and set(multi[0].trips) == set(store.locations()[0].trips)
    assert stage.plan_groups(store, dataclasses.replace(rc, splits=("val",))) == []


def test_group_folder_and_renders(world, single):
    store, root, rc, seg, _ = world
    group, res = single
    padded = pseudo_label_grid().padded(PSEUDO_LABEL_PAD_PX)
    trip = store.trip(group.location, group.trips[0])
    assert set(res.keyframes) == {f.token for f in trip.keyframes}
    assert not (res.root / "checkpoint.pt").exists()
    stats = res.field.stats
    assert stats.optimise.steps == rc.epochs * len(trip.frames) * len(trip.cameras) and stats.lidar
    # field.json and index.json are what the records write
    assert stage.read_json(res.root / "field.json") == res.field.to_json()
    assert stage.read_json(res.root / res.render.name / "index.json") == res.render.to_json()
    for token, entry in res.keyframes.items():
        bev = res.bev(token)
        assert bev.classes.shape == padded.shape and bev.rgb.shape == (*padded.shape, 3)
        inner = bev.observed[PSEUDO_LABEL_PAD_PX:-PSEUDO_LABEL_PAD_PX, PSEUDO_LABEL_PAD_PX:-PSEUDO_LABEL_PAD_PX]
        assert entry.coverage == pytest.approx(inner.mean()) and 0.05 < entry.coverage < 0.5
        assert (bev.classes[~bev.observed] == RoadClass.MASK).all()
        assert np.isfinite(bev.height[bev.observed]).all()


def test_finished_group_is_reused(world, single, monkeypatch):
    store, root, rc, seg, _ = world
    group, res = single

    def boom(*a, **k):
        raise AssertionError("optimised again")

    monkeypatch.setattr(stage, "_prepare", boom)
    again = stage.reconstruct_group(store, group, rc, seg, root, progress=False)
    assert again == res


def test_bev_classes_and_height_against_the_truth(world, single):
    store, _, _, _, wcfg = world
    _, res = single
    s = score_group(store, res, build_location(wcfg, 0)).summary()
    # 64 x 32 px images: road and outside come out well, thin paint barely (measured mIoU 0.5, chance 0.18)
    assert s["miou"] > s["chance_miou"] + 0.2, s
    assert s["iou"]["road"] > 0.6 and s["iou"]["outside"] > 0.4, s["iou"]
    assert s["pixel_accuracy"] > 0.75
    assert s["z"]["mean_abs_m"] < 0.03, s["z"]  # LiDAR on; the truth is the ray-cast ground itself


def test_multi_trip_covers_more(world, single):
    store, root, rc, seg, _ = world
    group = stage.plan_groups(store, dataclasses.replace(rc, multi_trip=True, group_distance=40.0))[0]
    multi = stage.reconstruct_group(store, group, rc, seg, root, progress=False)
    assert multi.field.stats.num_views == sum(len(store.trip(group.location, t).frames) * 6 for t in group.trips)
    cov = {t: e.coverage for t, e in multi.keyframes.items()}
    solo = single[1].keyframes
    assert all(cov[t] >= solo[t].coverage - 0.01 for t in solo)  # the other trip's path adds surfels
    assert np.mean([cov[t] for t in solo]) > np.mean([e.coverage for e in solo.values()])
