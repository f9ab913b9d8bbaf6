"""Error models of the synthetic segmenter (mapping.semantics.seg_errors): each one's effect on a tiny
analytic street, world anchoring across views, switch-off identity, validation, cache keys, presets."""

import dataclasses
import hashlib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from scipy import ndimage

import _seg_fixtures as F
from engine.recon.config import ReconConfig
from mapping.configs import register_configs, to_dataclass
from mapping.conventions import RoadClass
from mapping.labels.segment_cache import segmentation_root
from mapping.semantics import seg_errors as E
from mapping.semantics.segmenters import SegmenterConfig, SegmentRequest, SyntheticSegmenter
from mapping.semantics.taxonomy import FINE_TO_ROAD_LUT

CONF = str(Path(__file__).resolve().parents[1] / "conf")
register_configs()
LANE, XWALK, ROAD, OUTSIDE = (int(RoadClass.LANE_MARKING), int(RoadClass.CROSSWALK), int(RoadClass.ROAD),
                              int(RoadClass.OUTSIDE))


def _only(name: str, strength: float = 0.0, **params) -> SyntheticSegmenter:
    """The segmenter with one model on (at severity 1 unless given) and no per-image stand-in errors."""
    params.setdefault("severity", 1.0)
    return SyntheticSegmenter(SegmenterConfig(strength=strength, **{name: E.MODEL_CONFIGS[name](enabled=True, **params)}))


def _road(fine: np.ndarray) -> np.ndarray:
    return FINE_TO_ROAD_LUT[fine]


def _cells(req: SegmentRequest, sel: np.ndarray, cell_m: float = 0.2) -> dict:
    """World cell (cell_m grid) -> pixel indices of the selected pixels."""
    g = E.ground_points(req.depth, req.intrinsics, req.cam_to_world)
    ij = np.floor(g.xyz[..., :2] / cell_m).astype(np.int64)
    out: dict = {}
    for y, x in zip(*np.nonzero(sel & g.valid)):
        out.setdefault((int(ij[y, x, 0]), int(ij[y, x, 1])), []).append((y, x))
    return out


def _decisions(seg, req, cls: int) -> dict:
    """World cell -> whether the segmenter changed the cell's pixels of true road class cls (majority)."""
    out = seg.segment(req)
    changed = _road(out) != _road(req.true_label)
    return {c: np.mean([changed[p] for p in px]) > 0.5
            for c, px in _cells(req, _road(req.true_label) == cls).items()}


# switch-off identity ----------------------------------------------------------------------------------------------

# sha256 of today's output (main at d07ad66, before the error models existed; numpy 2 / OpenCV 4) on the street
# scene: strengths 0.5 and 1, a day and a night view. Every model off must reproduce it bit for bit.
TODAY = "ae1be4b29c303f630b10fd3b78a6655bcf0dd06415de6dbc1819babe17a04ef8"


def _digest(cfg_of) -> str:
    h = hashlib.sha256()
    for strength in (0.5, 1.0):
        seg = SyntheticSegmenter(cfg_of(strength))
        for x0, night in ((0.0, False), (3.0, True)):
            r = F.view(x0, night=night)
            h.update(seg.segment(r).tobytes())
    return h.hexdigest()


def test_switches_off_give_todays_output():
    assert _digest(lambda s: SegmenterConfig(strength=s)) == TODAY
    # a model switched off with any severity changes nothing
    off = {n: cls(enabled=False, severity=1.0) for n, cls in E.MODEL_CONFIGS.items()}
    assert _digest(lambda s: SegmenterConfig(strength=s, **off)) == TODAY
    r = F.view(0.0)
    np.testing.assert_array_equal(SyntheticSegmenter(SegmenterConfig(strength=0.0, **off)).segment(r), r.true_label)


def test_world_noise_is_standard_normal_continuous_and_seeded():
    xy = np.random.default_rng(0).uniform(-500, 500, size=(200_000, 2))
    n = E.world_normal(xy, 2.0, seed=7)
    assert abs(n.mean()) < 0.03 and abs(n.std() - 1.0) < 0.03
    assert abs((n < -1.0).mean() - 0.1587) < 0.01  # exactly N(0, 1) at every point: fractions are exact
    np.testing.assert_array_equal(n, E.world_normal(xy, 2.0, seed=7))
    assert np.corrcoef(n, E.world_normal(xy, 2.0, seed=8))[0, 1] < 0.05
    step = E.world_normal(xy + 0.001, 2.0, seed=7) - n  # 1 mm apart: nearly the same value
    assert np.abs(step).max() < 0.02


# world-anchored models: effect, and the same decision in every view of a ground point ------------------------------

@pytest.mark.parametrize("name, cls, params", [
    ("worn_paint", LANE, {"scale_m": 0.5, "clustering": 0.0}), ("paint_confusion", XWALK, {"severity": 0.7}),
    ("curb", OUTSIDE, {"scale_m": 2.0}), ("bias", OUTSIDE, {})])
def test_world_models_agree_between_views(name, cls, params):
    seg = _only(name, **params)
    a = _decisions(seg, F.view(0.0, key="f0/CAM_FRONT"), cls)
    b = _decisions(seg, F.view(0.8, 0.2, key="f1/CAM_FRONT", yaw_deg=5.0), cls)
    common = sorted(set(a) & set(b))
    assert len(common) > 20
    changed = [c for c in common if a[c] or b[c]]
    assert len(changed) > 5, "the model changed nothing the views share"
    agree = np.mean([a[c] == b[c] for c in changed])
    assert agree > 0.7, f"{name}: views disagree on {1 - agree:.0%} of the changed ground"


def test_flicker_differs_between_frames():
    seg = _only("flicker", bad_frame_prob=1.0)
    a = _decisions(seg, F.view(0.0, key="f0/CAM_FRONT"), ROAD)
    b = _decisions(seg, F.view(0.0, key="f1/CAM_FRONT"), ROAD)
    changed = [c for c in a if a[c] or b[c]]
    assert len(changed) > 20
    assert np.mean([a[c] == b[c] for c in changed]) < 0.5  # independent between frames


def test_worn_paint_misses_paint_at_every_range():
    rates = {}
    for sev in (0.2, 0.8):
        seg = _only("worn_paint", severity=sev, clustering=0.0, scale_m=0.5)
        lane_px = missed = near = far = xw_px = xw_missed = 0
        for k, x0 in enumerate(np.arange(0.0, 60.0, 3.0)):
            r = F.view(x0, key=f"f{k}/CAM_FRONT")
            out, true = _road(seg.segment(r)), _road(r.true_label)
            lane, xw = true == LANE, true == XWALK
            miss = lane & (out == ROAD)
            lane_px, missed = lane_px + lane.sum(), missed + miss.sum()
            near, far = near + (miss & (r.depth < 6)).sum(), far + (miss & (r.depth > 12)).sum()
            xw_px, xw_missed = xw_px + xw.sum(), xw_missed + (xw & (out == ROAD)).sum()
        rates[sev] = missed / lane_px
        assert near > 0 and far > 0  # at every range, unlike the stand-in's fading beyond marking_fade_start_m
        assert xw_missed / xw_px < rates[sev]  # zebras are missed crosswalk_factor as often
    # the missed share follows the severity (exact in expectation; ~20 dashes of patches seen here)
    assert 0.05 < rates[0.2] < 0.4 and 0.6 < rates[0.8] < 0.95


def test_curb_displaces_and_loses_the_border_and_takes_driveways():
    r = F.view(15.0, 1.0, yaw_deg=60.0)  # looking across the left curb and the driveway
    true = _road(r.true_label)
    out = _road(_only("curb", scale_m=2.0, lost_fraction=0.0, driveway_fraction=0.0).segment(r))
    assert ((true == OUTSIDE) & (out == ROAD)).sum() > 50  # road spills over the curb somewhere ...
    assert ((true == ROAD) & (out == OUTSIDE)).sum() > 50  # ... and is cut short elsewhere
    lost = _road(_only("curb", spread_m=0.0, lost_fraction=1.0, lost_depth_m=1.5, driveway_fraction=0.0).segment(r))
    g = E.ground_points(r.depth, r.intrinsics, r.cam_to_world)
    grown = (true == OUTSIDE) & (lost == ROAD)
    y = np.abs(g.xyz[..., 1])
    assert grown.any() and y[grown].max() < 3.5 + 1.5 + 0.05  # lost_depth_m beyond the curb line, no farther
    within = (true == OUTSIDE) & g.valid & (y < 4.8)
    assert (lost[within] == ROAD).mean() > 0.9  # image-nearest distances over-estimate a little far away
    drive = _only("curb", spread_m=0.0, lost_fraction=0.0, driveway_fraction=1.0).segment(r)
    was = r.true_label == F.DRIVEWAY
    assert was.sum() > 100 and (drive[was] == E.ROAD_ID).all()
    assert (_only("curb", severity=0.0).segment(r) == r.true_label).all()


def test_bias_moves_the_border_by_its_offset_and_thins_paint():
    r = F.view(15.0, 1.0, yaw_deg=60.0)
    g = E.ground_points(r.depth, r.intrinsics, r.cam_to_world)
    true = _road(r.true_label)
    out = _road(_only("bias", road_growth_m=0.5, paint_growth_m=0.0).segment(r))
    grown = (true == OUTSIDE) & (out == ROAD)
    y = np.abs(g.xyz[..., 1])
    assert grown.sum() > 50 and y[grown].max() < 4.0 + 0.05  # 0.5 m beyond the curb line at |y| = 3.5
    assert not ((true == ROAD) & (out == OUTSIDE)).any()
    near = F.view(0.0)
    thin = _road(_only("bias", road_growth_m=0.0, paint_growth_m=-0.06).segment(near))
    lane = _road(near.true_label) == LANE
    assert (thin == LANE).sum() < 0.8 * lane.sum() and ((thin == LANE) <= lane).all()


def test_paint_confusion_fragments_crossings_and_confuses_paint():
    r = F.view(4.0)
    true = _road(r.true_label)
    parts = lambda m: ndimage.label(ndimage.binary_closing(m, np.ones((3, 9))))[1]  # noqa: E731 (stripes joined)
    frag = _road(_only("paint_confusion", crossing_drop=0.5, crossing_as_lane=0.0, markings_as_lane=0.0,
                       edge_as_lane=0.0).segment(r))
    assert parts(true == XWALK) == 1 and parts(frag == XWALK) >= 2  # the crossing falls apart
    as_lane = _only("paint_confusion", crossing_drop=0.0, crossing_as_lane=1.0, markings_as_lane=1.0,
                    edge_as_lane=0.0).segment(r)
    assert (_road(as_lane)[true == XWALK] == LANE).all()
    stop = r.true_label == F.STOP
    assert stop.sum() > 20 and (_road(as_lane)[stop] == LANE).all()  # the stop line becomes a "divider"
    side = F.view(15.0, 1.0, yaw_deg=60.0)
    edge = _road(_only("paint_confusion", crossing_drop=0.0, crossing_as_lane=0.0, markings_as_lane=0.0,
                       edge_as_lane=1.0, edge_width_m=0.2).segment(side))
    g = E.ground_points(side.depth, side.intrinsics, side.cam_to_world)
    false_line = (_road(side.true_label) == ROAD) & (edge == LANE)
    assert false_line.sum() > 20 and (np.abs(g.xyz[..., 1][false_line]) > 3.5 - 0.2 - 0.05).all()


def test_low_light_errs_where_the_image_is_dark():
    seg = _only("low_light")
    dark, bright = F.view(0.0, rgb_level=15), F.view(0.0, rgb_level=200)
    paint = np.isin(_road(dark.true_label), [LANE, XWALK])
    lost = paint & (_road(seg.segment(dark)) == ROAD)
    assert lost.sum() > 0.5 * paint.sum()
    np.testing.assert_array_equal(seg.segment(bright), bright.true_label)


def test_flicker_rate_follows_severity():
    rates = []
    for sev in (0.3, 1.0):
        seg = _only("flicker", severity=sev, bad_frame_prob=0.0, base_fraction=0.2)
        changed = []
        for k in range(12):
            r = F.view(0.0, key=f"f{k}/CAM_FRONT")
            ground = np.isin(_road(r.true_label), [LANE, XWALK, ROAD, OUTSIDE])
            changed.append((_road(seg.segment(r)) != _road(r.true_label))[ground].mean())
        rates.append(float(np.mean(changed)))
    assert abs(rates[0] - 0.06) < 0.04 and abs(rates[1] - 0.2) < 0.08


# validation, cache keys, presets ------------------------------------------------------------------------------------

def test_bad_config_and_missing_geometry():
    with pytest.raises(ValueError, match=r"segmenter\.worn_paint\.severity"):
        E.WornPaintConfig(severity=1.5)
    with pytest.raises(ValueError, match=r"segmenter\.curb\.scale_m"):
        E.CurbConfig(scale_m=0.0)
    with pytest.raises(ValueError, match=r"segmenter\.flicker\.enabled"):
        E.FlickerConfig(enabled="yes")
    with pytest.raises(TypeError, match=r"segmenter\.bias"):
        SegmenterConfig(bias={"enabled": True})
    r = F.view(0.0)
    bare = SegmentRequest(rgb=r.rgb, key=r.key, true_label=r.true_label, depth=r.depth)
    with pytest.raises(ValueError, match="intrinsics, cam_to_world"):
        _only("worn_paint").segment(bare)
    _only("flicker").segment(bare)  # image-anchored models need no geometry


def test_segmentation_cache_key_ignores_switched_off_models():
    store, rc = SimpleNamespace(name="w"), ReconConfig()
    base = segmentation_root(store, SegmenterConfig(), rc, "d").name
    assert base == "synthetic-0fab7d02e426"  # the key of main at d07ad66: existing caches stay valid
    off = SegmenterConfig(worn_paint=E.WornPaintConfig(enabled=False, severity=0.9))
    assert segmentation_root(store, off, rc, "d").name == base
    on = dataclasses.replace(off, worn_paint=E.WornPaintConfig(enabled=True, severity=0.9))
    assert segmentation_root(store, on, rc, "d").name != base


def test_presets():
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        get = lambda p: to_dataclass(compose("config", overrides=[f"segmenter={p}"]).segmenter, SegmenterConfig)  # noqa: E731
        clean, default, realistic, hard = (get(p) for p in ("synthetic_clean", "synthetic", "synthetic_realistic",
                                                           "synthetic_hard"))
    assert clean == default == SegmenterConfig()
    assert realistic.enabled_models() == hard.enabled_models() == E.WORLD_MODELS + E.IMAGE_MODELS
    for name in E.MODEL_CONFIGS:
        assert getattr(hard, name).severity >= getattr(realistic, name).severity > 0


@pytest.mark.parametrize("name", sorted(E.MODEL_CONFIGS))
def test_models_leave_the_request_untouched(name):
    r = F.view(15.0, 1.0, yaw_deg=60.0)
    before = r.true_label.copy()
    _only(name, strength=0.5).segment(r)
    np.testing.assert_array_equal(r.true_label, before)
