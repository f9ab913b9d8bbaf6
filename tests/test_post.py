"""Post-processing end to end (mapping.labels.post) on the painted BEV of _bev_fixtures.

Bounds on the symmetric mean Chamfer distance to the painted truth, at 20 px/m:
- dividers and crossings <= 0.06 m: skeleton and contour pixels lie within half a pixel
  diagonal (0.035 m) of the painted centre line / outline, and the RDP result stays
  within its final tolerance (<= 1 px = 0.05 m on these gentle curves) of those pixels.
- boundaries <= 0.25 m: on top of that, the reference's 5 px erosion of the outside
  region moves the boundary 2 px (0.10 m) into the outside, the boundary band lies half
  a pixel beyond the road edge, and the curbs are painted with +-0.12 m jitter.
All are far below the evaluator's smallest threshold (0.5 m). At 10 px/m the pixel
terms double: 0.12 m and 0.3 m.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import shapely

from mapping.configs import register_configs, to_dataclass
from mapping.conventions import BEV, PSEUDO_LABEL_PAD_PX, BevGrid, MapClass, RoadClass, pseudo_label_grid
from mapping.labels.post import PostConfig, PseudoLabel, StepTimes, postprocess
from tests._bev_fixtures import CROSS_X, _Painter, chamfer, directed, make_scene

CONF = Path(__file__).resolve().parents[1] / "conf"
REFERENCE = dict(
    symbol_width_ratio=0.0, crosswalk_close_px=0, boundary_includes_markings=False, join_gap_px=0.0,
    mask_touch_spares_lanes=False, lane_min_skeleton_px=50.0, crosswalk_clip_min_area_px=0.0,
)  # fmt: skip


@pytest.fixture(scope="module")
def scene():
    return make_scene()


@pytest.fixture(scope="module")
def label(scene) -> PseudoLabel:
    return postprocess(scene.class_map, scene.observed)


def _of(label: PseudoLabel, cls: MapClass) -> list[np.ndarray]:
    return [e.points for e in label.vectors.of_class(cls)]


def _match(truth: list[np.ndarray], got: list[np.ndarray], bound: float) -> list[int]:
    """One recovered element per truth element (distinct), each within bound; returns their indices."""
    assert len(got) == len(truth), f"{len(got)} elements for {len(truth)} true ones"
    idx = []
    for t in truth:
        d = [chamfer(t, g) for g in got]
        i = int(np.argmin(d))
        assert d[i] <= bound, f"Chamfer {d[i]:.3f} m > {bound} m for the truth from {t[0]} to {t[-1]}"
        idx.append(i)
    assert len(set(idx)) == len(idx)
    return idx


def test_dividers_recovered_and_dashes_joined(scene, label):
    dividers = _of(label, MapClass.DIVIDER)
    idx = _match(scene.dividers, dividers, 0.06)
    for t, i in zip(scene.dividers, idx):
        assert directed(dividers[i], t).max() <= 0.1  # no recovered point strays
    # the dashed line before the crosswalk (dashes 3 m, gaps 6 m) is one element spanning it
    dashed = dividers[idx[2]]
    assert scene.dividers[2][0, 0] == -30.0
    assert shapely.LineString(dashed).length > 0.97 * shapely.LineString(scene.dividers[2]).length


def test_arrow_and_edge_line_are_not_dividers(scene, label):
    dividers = [shapely.LineString(p) for p in _of(label, MapClass.DIVIDER)]
    arrow = shapely.Point(scene.arrow_xy)
    assert min(d.distance(arrow) for d in dividers) > 1.0
    edge = [shapely.LineString(p) for p in scene.edge_line]
    assert all(d.distance(e) > 1.0 for d in dividers for e in edge)


def test_arrow_becomes_a_divider_without_the_symbol_rule(scene):
    # what the extension is for: with the reference's thickness rule only, the arrow stays
    label = postprocess(scene.class_map, scene.observed, PostConfig(symbol_width_ratio=0.0))
    arrow = shapely.Point(scene.arrow_xy)
    assert min(shapely.LineString(p).distance(arrow) for p in _of(label, MapClass.DIVIDER)) < 0.5


def test_edge_line_is_a_divider_without_the_filter(scene):
    label = postprocess(scene.class_map, scene.observed, PostConfig(near_dist_px=0.0))
    edge = shapely.MultiLineString([shapely.LineString(p) for p in scene.edge_line])
    along_edge = [p for p in _of(label, MapClass.DIVIDER) if shapely.distance(shapely.points(p), edge).max() < 0.1]
    assert along_edge and sum(shapely.LineString(p).length for p in along_edge) > 0.9 * edge.length


def test_crosswalk_is_one_closed_polygon(scene, label):
    (cw,) = _of(label, MapClass.PED_CROSSING)
    assert np.array_equal(cw[0], cw[-1]) and len(cw) <= 20
    truth = scene.crossings[0]
    assert chamfer(cw, truth) <= 0.06
    got, want = shapely.Polygon(cw), shapely.Polygon(truth)
    assert got.intersection(want).area / got.union(want).area > 0.95
    assert shapely.Polygon(cw).exterior.is_ccw  # counter-clockwise in ego xy


def test_stripes_stay_separate_without_closing(scene):
    label = postprocess(scene.class_map, scene.observed, PostConfig(crosswalk_close_px=0))
    assert len(_of(label, MapClass.PED_CROSSING)) == 10


def test_boundaries_recovered_around_the_car(scene, label):
    boundaries = _of(label, MapClass.BOUNDARY)
    idx = _match(scene.boundaries, boundaries, 0.25)
    for t, i in zip(scene.boundaries, idx):
        assert directed(boundaries[i], t).max() <= 0.4
    car = shapely.Polygon(scene.car)
    assert all(shapely.LineString(b).distance(car) > 0.0 for b in boundaries)  # cut where the car hides the curb
    # the boundary runs on through the crosswalk (its stripes reach almost to the curb)
    right = boundaries[idx[2]]
    assert right[:, 0].min() < CROSS_X[0] - 5 and right[:, 0].max() > CROSS_X[1] + 5


def test_elements_are_inside_the_range_and_short(label):
    for e in label.vectors.elements:
        assert len(e.points) <= 20
        assert np.all(BEV.contains(e.points))
        if e.is_polygon:
            assert np.array_equal(e.points[0], e.points[-1])


def test_mask_and_coverage(scene, label):
    assert label.mask.shape == BEV.with_resolution(0.05).shape and label.mask.dtype == bool
    truth = scene.true_observed
    iou = (label.mask & truth).sum() / (label.mask | truth).sum()
    assert iou > 0.995
    assert abs(label.coverage - truth.mean()) < 0.002 and label.coverage == pytest.approx(label.mask.mean())
    # the car is unobserved; the mask speck enclosed by road (x = 24 m) became road
    rc = BEV.with_resolution(0.05).xy_to_pixel(np.array([np.mean(scene.car, 0), [24.0, 24.0**2 * 0.002]])).astype(int)
    assert not label.mask[rc[0, 0], rc[0, 1]] and label.mask[rc[1, 0], rc[1, 1]]
    implicit = postprocess(scene.class_map)  # observed = not the mask class
    assert np.array_equal(implicit.mask, label.mask) and len(implicit.vectors.elements) == len(label.vectors.elements)


def test_unobserved_band_cuts_elements(scene):
    grid = BEV.with_resolution(0.05)
    observed = scene.observed.copy()
    r0, r1 = (grid.padded(80).xy_to_pixel(np.array([[2.0, 0.0], [0.0, 0.0]]))[:, 0]).astype(int)
    observed[r0:r1] = False  # x in [0, 2] m not rendered
    label = postprocess(scene.class_map, observed)
    band = shapely.box(0.05, -15, 1.95, 15)
    assert not label.mask[r0 - 80 + 1 : r1 - 80 - 1].any()
    lines = _of(label, MapClass.DIVIDER) + _of(label, MapClass.BOUNDARY)
    assert all(not shapely.LineString(p).intersects(band) for p in lines)
    assert len(_of(label, MapClass.BOUNDARY)) == 5 and len(_of(label, MapClass.DIVIDER)) == 6


def test_other_resolution_scales_thresholds():
    grid = BevGrid(resolution=0.1)
    scene = make_scene(grid=grid, pad_px=40)
    label = postprocess(scene.class_map, scene.observed, grid=grid, pad_px=40)
    assert label.mask.shape == grid.shape
    _match(scene.dividers, _of(label, MapClass.DIVIDER), 0.12)
    _match(scene.crossings, _of(label, MapClass.PED_CROSSING), 0.12)
    _match(scene.boundaries, _of(label, MapClass.BOUNDARY), 0.3)


def test_reference_config_differs_only_by_extensions(scene):
    ref = postprocess(scene.class_map, scene.observed, PostConfig(**REFERENCE))
    assert len(_of(ref, MapClass.PED_CROSSING)) == 10  # one per stripe
    dividers = [shapely.LineString(p) for p in _of(ref, MapClass.DIVIDER)]
    dashed = shapely.MultiLineString([shapely.LineString(t) for t in scene.dividers[2:]])
    on_dashed = [d for d in dividers if shapely.distance(shapely.points(np.asarray(d.coords)), dashed).max() < 0.1]
    assert len(on_dashed) == 5 and all(d.length < 3.1 for d in on_dashed)  # the five dashes in range, apart
    assert min(d.distance(shapely.Point(scene.arrow_xy)) for d in dividers) < 0.5  # and the arrow
    assert len(dividers) == 5 + 2 + 1
    _match(scene.boundaries, _of(ref, MapClass.BOUNDARY), 0.25)


def test_step_times_are_recorded(scene):
    times = StepTimes()
    postprocess(scene.class_map, scene.observed, times=times)
    assert len(times.seconds) == 9 and all(v >= 0 for v in times.seconds.values())
    assert set(times.cpu_seconds) == set(times.seconds)


def test_input_validation(scene):
    with pytest.raises(ValueError, match="class_map"):
        postprocess(scene.class_map[1:])
    with pytest.raises(ValueError, match="class_map"):
        postprocess(scene.class_map.astype(np.int32))
    with pytest.raises(ValueError, match="class_map"):
        postprocess(np.full_like(scene.class_map, 7))
    with pytest.raises(ValueError, match="observed"):
        postprocess(scene.class_map, scene.observed.astype(np.uint8))
    with pytest.raises(ValueError, match="max_points"):
        PostConfig(max_points=3)
    with pytest.raises(ValueError, match="rdp"):
        PostConfig(rdp_step_px=0.0)


def test_in_pixels_scaling():
    cfg = PostConfig()
    assert cfg.in_pixels(0.05) == cfg
    half = cfg.in_pixels(0.1)  # 10 px/m
    assert half.lane_dilate_px == 8 and half.thick_lane_kernel_px == 20 and half.outside_erode_px == 2
    assert half.enclosed_mask_max_area_px == pytest.approx(5e4 / 4) and half.near_dist_px == pytest.approx(8.5)
    assert half.rdp_eps_px == pytest.approx(0.125) and half.min_branch_px == pytest.approx(20)
    assert half.near_fraction == cfg.near_fraction and half.max_points == cfg.max_points
    assert half.join_angle_deg == cfg.join_angle_deg and half.symbol_width_ratio == cfg.symbol_width_ratio
    unscaled = {f.name for f in dataclasses.fields(PostConfig) if "scale" not in f.metadata}
    assert unscaled == {
        "symbol_width_ratio", "join_angle_deg", "boundary_includes_markings", "max_points", "near_fraction",
        "reference_px_per_m", "mask_touch_spares_lanes",
    }  # fmt: skip


def test_hydra_group_composes_to_schema():
    from hydra import compose, initialize_config_dir
    from hydra.errors import ConfigCompositionException
    from omegaconf.errors import ValidationError

    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        default = to_dataclass(compose(overrides=["+post=default"]).post, PostConfig)
        assert default == PostConfig()
        ref = to_dataclass(compose(overrides=["+post=reference"]).post, PostConfig)
        assert ref == PostConfig(**REFERENCE)
        tuned = to_dataclass(compose(overrides=["+post=default", "post.lane_dilate_px=25"]).post, PostConfig)
        assert tuned.lane_dilate_px == 25
        with pytest.raises((ConfigCompositionException, ValidationError)):
            compose(overrides=["+post=default", "post.lane_dilate=25"])


# ----------------------------------------------------------------------------- the synthetic world's paint
# Dashes of the world (conf/world/default.yaml): 2-3 m long, gaps 3-6 m, paint 0.1-0.2 m.
# The scenes below use the hardest end (2 m dashes, 6 m gaps, 0.1 m paint) on a road
# surface filling the padded raster.


def _curve(kind: str, s: np.ndarray) -> np.ndarray:
    """Ego xy at arc length s: a straight line at 35 deg to x, or an arc of radius 40 m
    (the world's minimum curve radius is 35 m) through the origin, heading along x."""
    if kind == "diagonal":
        a = np.radians(35.0)
        return np.stack([s * np.cos(a), s * np.sin(a)], 1)
    return np.stack([40.0 * np.sin(s / 40.0), 40.0 * np.cos(s / 40.0) - 40.0], 1)


def _dashed_scene(kind: str, phase: float, dash: float = 2.0, gap: float = 6.0, width: float = 0.1):
    """Padded class map of one dashed line and its truth (first to last dash touching
    the raster, clipped to the BEV range)."""
    padded = pseudo_label_grid().padded(PSEUDO_LABEL_PAD_PX)
    image = np.full(padded.shape, int(RoadClass.ROAD), np.uint8)
    paint = _Painter(padded, image)
    raster = shapely.box(padded.x_range[0], padded.y_range[0], padded.x_range[1], padded.y_range[1])
    seen = []
    for s0 in np.arange(-60.0 + phase, 60.0, dash + gap):
        pts = _curve(kind, np.linspace(s0, s0 + dash, 20))
        paint.line(pts, width, RoadClass.LANE_MARKING)
        if shapely.LineString(pts).intersects(raster):
            seen.append(s0)
    line = shapely.LineString(_curve(kind, np.linspace(seen[0], seen[-1] + dash, 400)))
    return image, np.asarray(line.intersection(shapely.box(-30, -15, 30, 15)).coords)


@pytest.mark.parametrize("kind", ["diagonal", "curve"])
@pytest.mark.parametrize("phase", [0.0, 2.9, 6.1])
def test_short_dashes_join_into_one_divider(kind, phase):
    image, truth = _dashed_scene(kind, phase)
    (divider,) = _of(postprocess(image), MapClass.DIVIDER)
    # 0.15 m: pixel terms as above (<= 0.06 m) plus the chords across the 6 m gaps of the
    # 40 m arc (sagitta 6^2 / (8 * 40) = 0.11 m at a bridge's middle, less on average)
    assert chamfer(truth, divider) <= 0.15
    assert shapely.LineString(divider).length > 0.98 * shapely.LineString(truth).length
    # the reference drops every dash: its 50 px skeleton minimum is 2.5 m
    assert _of(postprocess(image, cfg=PostConfig(**REFERENCE)), MapClass.DIVIDER) == []


def test_lone_dash_kept_short_fragment_dropped():
    padded = pseudo_label_grid().padded(PSEUDO_LABEL_PAD_PX)
    image = np.full(padded.shape, int(RoadClass.ROAD), np.uint8)
    _Painter(padded, image).line(np.array([[10.0, 2.0], [12.0, 2.0]]), 0.1, RoadClass.LANE_MARKING)  # 2 m dash
    _Painter(padded, image).line(np.array([[-10.0, -5.0], [-9.0, -5.0]]), 0.1, RoadClass.LANE_MARKING)  # 1 m
    (dash,) = _of(postprocess(image), MapClass.DIVIDER)
    assert chamfer(np.array([[10.0, 2.0], [12.0, 2.0]]), dash) <= 0.06


def test_dash_cut_by_unobserved_land_is_kept():
    # a dashed line along x running into unobserved land at x = -20 m, its last dash cut there
    padded = pseudo_label_grid().padded(PSEUDO_LABEL_PAD_PX)
    image = np.full(padded.shape, int(RoadClass.ROAD), np.uint8)
    paint = _Painter(padded, image)
    for x0 in np.arange(-21.0, 34.0, 6.0):  # 2.5 m dashes, 3.5 m gaps; the first covers [-21, -18.5]
        paint.line(np.array([[x0, 0.0], [x0 + 2.5, 0.0]]), 0.15, RoadClass.LANE_MARKING)
    paint.polygon(np.array([[-40.0, -25.0], [-20.0, -25.0], [-20.0, 25.0], [-40.0, 25.0]]), RoadClass.MASK)
    (divider,) = _of(postprocess(image), MapClass.DIVIDER)
    assert divider[:, 0].min() < -19.5  # reaches the cut dash (1.5 m of it observed)
    (shorter,) = _of(postprocess(image, cfg=PostConfig(mask_touch_spares_lanes=False)), MapClass.DIVIDER)
    assert -15.5 < shorter[:, 0].min() < -14.5  # the reference rule removes it: the line starts a dash later


def test_crosswalk_cut_by_the_range_edge_keeps_its_sliver():
    # a 3 m deep crosswalk reaching 0.4 m into the range at x = 30 m (the GT keeps that sliver)
    padded = pseudo_label_grid().padded(PSEUDO_LABEL_PAD_PX)
    image = np.full(padded.shape, int(RoadClass.ROAD), np.uint8)
    cw = np.array([[29.6, -5.0], [32.6, -5.0], [32.6, 5.0], [29.6, 5.0]])
    _Painter(padded, image).polygon(cw, RoadClass.CROSSWALK)
    (sliver,) = _of(postprocess(image), MapClass.PED_CROSSING)
    want = shapely.box(29.6, -5.0, 30.0, 5.0)
    got = shapely.Polygon(sliver)
    assert got.intersection(want).area / got.union(want).area > 0.8
