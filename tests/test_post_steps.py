"""Unit tests of the post-processing steps (mapping.labels.morphology / vectorize).

Component rules are checked against slow oracles written from the paper's wording
(one full-image mask per component, as the reference does) on random class maps;
raster crops against the same operation on the whole raster; vector steps on shapes
whose answer is known by construction.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import shapely
from scipy import ndimage
from skimage.morphology import skeletonize

from mapping.labels import morphology as morph
from mapping.labels import vectorize as vec

MASK, LANE, CW, ROAD, OUT, BG = 0, 1, 2, 3, 4, 5
EIGHT = np.ones((3, 3), bool)


def _random_map(rng, shape=(48, 64), blobs=40) -> np.ndarray:
    """Road with outside and mask regions and random blobs of every class."""
    seg = np.full(shape, ROAD, np.uint8)
    seg[:, : shape[1] // 5] = OUT
    seg[:, -shape[1] // 6 :] = MASK
    for _ in range(blobs):
        r, c = rng.integers(0, shape[0]), rng.integers(0, shape[1])
        cv2.circle(seg, (int(c), int(r)), int(rng.integers(0, 5)), int(rng.integers(0, 6)), -1)
    for cls in range(6):  # rings: every class encloses something
        r, c = rng.integers(8, shape[0] - 8), rng.integers(8, shape[1] - 8)
        cv2.circle(seg, (int(c), int(r)), int(rng.integers(3, 7)), cls, 2)
    return seg


def _ring(comp: np.ndarray) -> np.ndarray:
    return ndimage.binary_dilation(comp, EIGHT) & ~comp


def _touches_edge(comp: np.ndarray) -> bool:
    return bool(comp[0].any() or comp[-1].any() or comp[:, 0].any() or comp[:, -1].any())


def _enclosed_oracle(seg, enclosing, max_area, ignore=()):
    out = seg.copy()
    free = (seg != enclosing) & ~np.isin(seg, ignore)
    labels, n = ndimage.label(free, EIGHT)
    for i in range(1, n + 1):
        comp = labels == i
        ring = seg[_ring(comp)]
        if ring.size and np.all(ring == enclosing) and not _touches_edge(comp) and comp.sum() <= max_area:
            out[comp] = enclosing
    return out


def _touching_oracle(seg, max_area, max_distance):
    out = seg.copy()
    dist = ndimage.distance_transform_edt(seg != MASK)
    for c in (LANE, CW, ROAD, OUT, BG):
        labels, n = ndimage.label(seg == c, EIGHT)
        for i in range(1, n + 1):
            comp = labels == i
            ring = seg[_ring(comp)]
            touches = np.any(ring == MASK) and np.any(ring != MASK)
            if touches and not _touches_edge(comp) and comp.sum() <= max_area and dist[comp].max() <= max_distance:
                out[comp] = MASK
    return out


# ----------------------------------------------------------------------------- raster steps


def test_ellipse_is_odd_and_centred():
    for k in (1, 4, 10, 15, 20, 40):
        e = morph.ellipse(k)
        assert e.shape[0] % 2 == 1 and e.shape[0] >= k
        np.testing.assert_array_equal(e, e[::-1, ::-1])  # symmetric about the anchor


@pytest.mark.parametrize("seed", range(6))
def test_remove_enclosed_matches_oracle(seed):
    rng = np.random.default_rng(seed)
    seg = _random_map(rng)
    cases = ((OUT, 60, ()), (CW, 60, ()), (MASK, 30, ()), (ROAD, 60, (LANE, CW)), (ROAD, 5, ()))
    for enclosing, max_area, ignore in cases:
        np.testing.assert_array_equal(
            morph.remove_enclosed(seg, enclosing, max_area, ignore), _enclosed_oracle(seg, enclosing, max_area, ignore)
        )


def test_remove_enclosed_cases():
    seg = np.full((40, 40), ROAD, np.uint8)
    seg[10:14, 10:14] = OUT  # enclosed, 16 px
    seg[10:13, 25:28] = MASK  # enclosed, mixed component: mask + outside
    seg[13, 25:28] = OUT
    seg[0:4, 30:34] = OUT  # touches the image border
    seg[25:35, 5:15] = OUT  # 100 px, too large
    seg[25:28, 25:28] = MASK  # next to a lane marking: not enclosed when lanes are ignored
    seg[28, 25] = LANE
    out = morph.remove_enclosed(seg, ROAD, 50, ignore=(LANE, CW))
    assert np.all(out[10:14, 10:14] == ROAD) and np.all(out[10:14, 25:28] == ROAD)
    assert np.all(out[0:4, 30:34] == OUT) and np.all(out[25:35, 5:15] == OUT)
    assert np.all(out[25:28, 25:28] == MASK) and out[28, 25] == LANE
    assert np.all(seg[10:14, 10:14] == OUT)  # input untouched


@pytest.mark.parametrize("seed", range(6))
def test_remove_small_touching_mask_matches_oracle(seed):
    rng = np.random.default_rng(100 + seed)
    seg = _random_map(rng)
    for max_area, max_distance in ((40, 8.0), (400, 50.0), (15, 3.0)):
        got = morph.remove_small_touching_mask(seg, max_area, max_distance)
        want = _touching_oracle(seg, max_area, max_distance)
        # the OpenCV 5x5 distance differs from the exact one by < 2 %: compare away from the threshold
        dist = ndimage.distance_transform_edt(seg != MASK)
        unsure = np.zeros_like(seg, bool)
        for c in range(1, 6):
            labels, n = ndimage.label(seg == c, EIGHT)
            far = ndimage.maximum(dist, labels, np.arange(1, n + 1)) if n else []
            for i, f in enumerate(far, 1):
                if abs(f - max_distance) < 0.02 * max_distance + 0.1:
                    unsure |= labels == i
        np.testing.assert_array_equal(got[~unsure], want[~unsure])


def test_remove_small_touching_mask_cases():
    seg = np.full((60, 80), ROAD, np.uint8)
    seg[:, 60:] = MASK
    seg[10:15, 55:60] = OUT  # touches mask and road: removed
    seg[30:34, 62:66] = OUT  # island inside the mask: left to step 1
    seg[40:44, 30:34] = OUT  # far from the mask
    seg[50:53, 5:59] = OUT  # touches the mask, but reaches 54 px away from it
    out = morph.remove_small_touching_mask(seg, 400, 50)
    assert np.all(out[10:15, 55:60] == MASK)
    assert np.all(out[30:34, 62:66] == OUT) and np.all(out[40:44, 30:34] == OUT) and np.all(out[50:53, 5:59] == OUT)
    assert np.array_equal(morph.remove_small_touching_mask(seg, 400, 0), seg)  # disabled


def _line(shape, pts, width, cls=LANE, base=ROAD):
    seg = np.full(shape, base, np.uint8)
    cv2.polylines(seg, [np.asarray(pts, np.int32)], False, cls, width)
    return seg


def test_remove_thick_lanes():
    seg = _line((200, 200), [(10, 20), (190, 20)], 3)
    cv2.circle(seg, (60, 120), 22, LANE, -1)  # contains a 41 px disk
    cv2.circle(seg, (150, 120), 18, LANE, -1)  # does not
    out = morph.remove_thick_lanes(seg, 40)
    assert np.all(out[20, 10:190] == LANE)
    assert np.all(out[100:140, 60] == ROAD) and np.all(out[110:130, 150] == LANE)


def _arrow_map(with_arrow: bool = True):
    """A 5 m arrow (0.36 m shaft, 1.4 m head) at 20 px/m next to a dash and a double line."""
    seg = np.full((260, 200), ROAD, np.uint8)
    if with_arrow:
        shaft = np.array([[40, 20], [47, 20], [47, 92], [40, 92]])
        head = np.array([[30, 92], [57, 92], [43, 120]])
        cv2.fillPoly(seg, [shaft, head], LANE)
    cv2.rectangle(seg, (100, 20), (103, 80), LANE, -1)  # 3 m dash, 0.2 m wide
    cv2.rectangle(seg, (150, 10), (152, 250), LANE, -1)  # double line merged into 0.5 m
    cv2.rectangle(seg, (153, 10), (159, 250), LANE, -1)
    return seg


def test_symbol_rule_removes_arrows_only():
    seg = _arrow_map()
    on = morph.remove_thick_lanes(seg, 41, symbol_min_width_px=12, symbol_width_ratio=2.0, symbol_max_length_px=200)
    off = morph.remove_thick_lanes(seg, 41)
    assert np.all(on[:, :60][seg[:, :60] == LANE] == ROAD)  # the whole arrow
    assert np.array_equal(on[:, 60:], seg[:, 60:])  # dash and double line kept
    assert np.array_equal(off, seg)
    # a long component is no symbol, whatever its widths
    short_window = morph.remove_thick_lanes(seg, 41, 12, 2.0, symbol_max_length_px=60)
    assert np.array_equal(short_window, seg)


def test_smooth_outside_crop_matches_whole_raster():
    rng = np.random.default_rng(3)
    for _ in range(4):
        seg = _random_map(rng, (120, 160), blobs=60)
        observed = rng.random(seg.shape) > 0.02
        got = morph.smooth_outside(seg, observed, 10, 20, 5)
        region = ((seg == OUT) | (seg == MASK)).astype(np.uint8)
        region = cv2.morphologyEx(region, cv2.MORPH_OPEN, morph.ellipse(10))
        region = cv2.erode(cv2.morphologyEx(region, cv2.MORPH_CLOSE, morph.ellipse(20)), morph.ellipse(5)).astype(bool)
        want = seg.copy()
        want[~region & (seg == OUT)] = ROAD
        want[region] = OUT
        want[~observed] = MASK
        np.testing.assert_array_equal(got, want)


def test_smooth_outside_geometry():
    seg = np.full((100, 120), ROAD, np.uint8)
    seg[:, :40] = OUT
    seg[45:49, 40:60] = OUT  # a 4 px spike into the road: opened away
    seg[70:74, 30:40] = ROAD  # a 4 px notch into the outside: closed
    out = morph.smooth_outside(seg, np.ones(seg.shape, bool), 10, 20, 5)
    assert np.all(out[45:49, 45:60] == ROAD) and np.all(out[70:74, 30:37] == OUT)
    # far from the spike and notch the border moved by the erosion radius (2 px) into the outside
    assert np.all(out[10:30, 37] == OUT) and np.all(out[10:30, 38:] == ROAD)


def test_drop_small_and_skeleton():
    mask = np.zeros((80, 80), bool)
    mask[5:8, 5:8] = True  # 9 px
    mask[20:30, 10:70] = True  # bar
    kept = morph.drop_small(mask, 9)
    assert not kept[5:8, 5:8].any() and kept[20:30, 10:70].all()
    skel = morph.skeleton(kept)
    np.testing.assert_array_equal(skel, skeletonize(kept))  # the crop changes nothing
    rows = np.nonzero(skel)[0]
    assert skel.sum() >= 40 and rows.min() >= 24 and rows.max() <= 25  # one pixel wide, in the middle


def test_lane_skeleton_joins_close_fragments_only():
    seg = np.full((60, 300), ROAD, np.uint8)
    for c0, c1 in ((10, 70), (80, 140), (160, 220)):  # gaps of 10 px then 20 px
        seg[30:33, c0:c1] = LANE
    skel = morph.lane_skeleton(seg, 15, 50)
    assert ndimage.label(skel, EIGHT)[1] == 2


def test_crosswalk_region_joins_stripes():
    seg = np.full((160, 300), ROAD, np.uint8)
    for k in range(10):
        seg[20:100, 20 + 20 * k : 30 + 20 * k] = CW  # 10 px stripes, 10 px gaps
    seg[140:143, 270:273] = CW  # small stray blob, far from the stripes
    assert ndimage.label(morph.crosswalk_region(seg, 25, 400), EIGHT)[1] == 1
    assert ndimage.label(morph.crosswalk_region(seg, 0, 400), EIGHT)[1] == 10
    joined = morph.crosswalk_region(seg, 25, 400)
    # gaps filled (a closing leaves shallow notches where the gaps open to the road)
    assert joined[26:94, 20:210].all() and not joined[:18].any() and not joined[120:].any()


def test_boundary_skeleton():
    seg = np.full((200, 100), ROAD, np.uint8)
    seg[:, :30] = OUT
    seg[90:110, 30] = LANE  # an edge line touching the curb
    with_markings = morph.boundary_skeleton(seg, 50, True)
    assert np.array_equal(np.nonzero(with_markings.any(0))[0], [29]) and with_markings[:, 29].all()
    road_only = morph.boundary_skeleton(seg, 50, False)  # the reference: cut where the line is
    assert not road_only[91:109, 29].any() and road_only[:89, 29].all() and road_only[111:, 29].all()
    seg[5:8, 60:63] = OUT  # a small outside island gives a ring of <= 50 px: dropped
    assert not morph.boundary_skeleton(seg, 50, True)[:, 40:].any()


# ----------------------------------------------------------------------------- vector steps


def _skel(shape, *polylines):
    img = np.zeros(shape, np.uint8)
    for p in polylines:
        cv2.polylines(img, [np.asarray(p, np.int32)], False, 1, 1)
    return skeletonize(img.astype(bool))


def _is_8_path(path):
    steps = np.abs(np.diff(path, axis=0))
    return bool(np.all(steps.max(1) == 1))


def test_skeleton_paths_line_and_branches():
    # main line of 200 px, branch of 60 px, twig of 10 px
    skel = _skel((120, 260), [(20, 60), (220, 60)], [(120, 60), (120, 119)], [(60, 60), (60, 50)])
    paths = vec.skeleton_paths(skel, 40)
    lengths = sorted(len(p) for p in paths)
    assert len(paths) == 2 and lengths[1] >= 200 and 55 <= lengths[0] <= 60
    assert all(_is_8_path(p) for p in paths)
    main = max(paths, key=len)
    assert np.all(np.abs(main[:, 0] - 60.5) <= 1) and np.all(main[:, 1] % 1 == 0.5)  # pixel centres
    assert vec.skeleton_paths(_skel((50, 50), [(5, 5), (30, 5)]), 40) == []


def test_skeleton_paths_short_piece_does_not_end_search():
    # after the main path, the first remaining piece is short, another one is long
    skel = _skel((200, 300), [(10, 100), (290, 100)], [(50, 100), (50, 90)], [(200, 100), (200, 180)])
    assert sorted(len(p) for p in vec.skeleton_paths(skel, 40))[0] >= 75


def test_simplify_iterative_rdp():
    line = np.stack([np.linspace(0, 100, 101), np.zeros(101)], 1)
    assert len(vec.simplify(line, 20, 0.25, 0.25)) == 2
    t = np.linspace(0, 2 * np.pi, 1000, endpoint=False)
    circle = np.stack([50 + 40 * np.cos(t), 50 + 40 * np.sin(t)], 1)
    ring = vec.simplify(circle, 20, 0.25, 0.25, closed=True)
    assert len(ring) <= 20 and np.array_equal(ring[0], ring[-1])
    assert np.allclose(np.linalg.norm(ring - 50, axis=1), 40, atol=1e-3)  # vertices are input points
    # the first tolerance of the sequence that fits: one step less does not
    wave = np.stack([np.arange(400.0), 5 * np.sin(np.arange(400) / 15)], 1)
    out = vec.simplify(wave, 20, 0.25, 0.25)
    tol = 0.25
    while len(cv2.approxPolyDP(wave.astype(np.float32).reshape(-1, 1, 2), tol, False)) > 20:
        tol += 0.25
    assert len(out) <= 20
    assert len(cv2.approxPolyDP(wave.astype(np.float32).reshape(-1, 1, 2), tol - 0.25, False)) > 20


def test_region_polygons():
    region = np.zeros((100, 120), bool)
    region[10:40, 20:80] = True
    region[20:30, 40:60] = False  # a hole: only the outer border counts
    region[60:90, 90:110] = True
    region[95:97, 5:7] = True  # 4 px: dropped
    polys = vec.region_polygons(region, 20, 0.25, 0.25, min_area=10)
    assert len(polys) == 2 and all(np.array_equal(p[0], p[-1]) for p in polys)
    big = max(polys, key=lambda p: shapely.Polygon(p).area)
    assert len(big) == 5  # four corners, closed
    want = shapely.box(10.5, 20.5, 39.5, 79.5)  # (row, col) of the border pixel centres
    assert shapely.Polygon(big).symmetric_difference(want).area < 1e-6


def _dash_paths(gap, n=4, length=60, row=50.5, reverse_every=2):
    paths, c = [], 10.5
    for k in range(n):
        p = np.stack([np.full(length, row), c + np.arange(length)], 1)
        paths.append(p[::-1] if k % reverse_every == 1 else p)
        c += length + gap
    return paths


def test_join_collinear_dashes():
    passable = np.ones((100, 600), bool)
    paths = _dash_paths(gap=40)
    rng = np.random.default_rng(0)
    joined = vec.join_collinear([paths[i] for i in rng.permutation(4)], passable, 200, 15, 40)
    assert len(joined) == 1 and len(joined[0]) == 240
    cols = joined[0][:, 1]
    assert np.all(np.diff(cols) > 0) or np.all(np.diff(cols) < 0)  # one direction throughout
    assert len(vec.join_collinear(paths, passable, 30, 15, 40)) == 4  # gaps longer than allowed
    blocked = passable.copy()
    blocked[:, 180:190] = False  # e.g. a crosswalk between the second and third dash
    assert len(vec.join_collinear(paths, blocked, 200, 15, 40)) == 2


def test_join_collinear_rejects_offset_and_angle():
    passable = np.ones((200, 400), bool)
    a = np.stack([np.full(60, 50.5), 10.5 + np.arange(60)], 1)
    b = np.stack([np.full(60, 100.5), 120.5 + np.arange(60)], 1)  # next lane: 50 px aside, 50 px ahead
    assert len(vec.join_collinear([a, b], passable, 200, 15, 40)) == 2
    t = np.radians(30)
    c = a[-1] + 40 * np.array([0, 1]) + np.arange(60)[:, None] * np.array([np.sin(t), np.cos(t)])
    assert len(vec.join_collinear([a, c], passable, 200, 15, 40)) == 2  # turns by 30 deg
    t5 = np.radians(5)
    c10 = a[-1] + 40 * np.array([0, 1]) + np.arange(60)[:, None] * np.array([np.sin(t5), np.cos(t5)])
    assert len(vec.join_collinear([a, c10], passable, 200, 15, 40)) == 1


def test_join_collinear_makes_no_cycles():
    passable = np.ones((300, 300), bool)
    sq = [
        np.stack([np.full(80, 50.5), 60.5 + np.arange(80)], 1),
        np.stack([60.5 + np.arange(80), np.full(80, 150.5)], 1),
        np.stack([np.full(80, 160.5), 140.5 - np.arange(80)], 1),
        np.stack([150.5 - np.arange(80), np.full(80, 50.5)], 1),
    ]  # four sides of a square with open corners: ends meet at 90 deg
    assert len(vec.join_collinear(sq, passable, 30, 70, 5)) == 1  # a chain, never a loop


def test_drop_near():
    boundary = np.array([[0.0, 0.0], [0.0, 400.0]])
    near = np.array([[10.0, 20.0], [10.0, 380.0]])  # 10 px aside along its whole length
    far = np.array([[25.0, 20.0], [25.0, 380.0]])
    across = np.array([[-100.0, 200.0], [100.0, 200.0]])
    polygon = np.array([[100.0, 100.0], [100.0, 300.0], [150.0, 300.0], [150.0, 100.0], [100.0, 100.0]])
    inside = np.array([[125.0, 120.0], [125.0, 280.0]])  # 25 px from the ring, but in the crossing
    kept = vec.drop_near([near, far, across, inside], [boundary], [polygon], 17, 0.8)
    assert [k.tolist() for k in kept] == [far.tolist(), across.tolist()]
    assert len(vec.drop_near([near], [], [], 17, 0.8)) == 1


def test_clip_lines_and_polygons():
    box = (0.0, 0.0, 100.0, 100.0)
    zigzag = np.array([[50.0, -20.0], [50.0, 50.0], [150.0, 50.0], [150.0, 60.0], [50.0, 60.0], [50.0, 120.0]])
    parts = vec.clip_lines([zigzag], box)
    assert len(parts) == 2 and all(shapely.box(*box).buffer(1e-9).contains(shapely.LineString(p)) for p in parts)
    assert np.isclose(sum(shapely.LineString(p).length for p in parts), 50 + 50 + 50 + 40)
    square = np.array([[50.0, 50.0], [50.0, 150.0], [90.0, 150.0], [90.0, 50.0], [50.0, 50.0]])
    (clipped,) = vec.clip_polygons([square], box, min_area=1)
    assert np.isclose(shapely.Polygon(clipped).area, 40 * 50) and np.array_equal(clipped[0], clipped[-1])
    assert vec.clip_polygons([square + 200], box, 1) == []


def test_skeleton_paths_min_path_for_lone_pieces():
    # a lone 30 px line and a 200 px line with a 30 px branch
    skel = _skel((120, 300), [(10, 20), (39, 20)], [(50, 60), (249, 60)], [(150, 61), (150, 90)])
    assert sorted(len(p) for p in vec.skeleton_paths(skel, 40)) == [200]
    kept = sorted(len(p) for p in vec.skeleton_paths(skel, 40, min_path_px=20))
    assert kept == [30, 200]  # the lone piece now counts, the branch still needs 40 px


def test_lane_dash_cut_by_mask_can_be_spared():
    seg = np.full((60, 200), ROAD, np.uint8)
    seg[:, 150:] = MASK
    seg[30:33, 130:150] = LANE  # the end of a dash, cut by the mask
    seg[30:33, 60:100] = LANE  # a whole dash
    every = morph.remove_small_touching_mask(seg, 400, 50)
    assert np.all(every[30:33, 130:150] == MASK) and np.all(every[30:33, 60:100] == LANE)
    spared = morph.remove_small_touching_mask(seg, 400, 50, classes=(CW, ROAD, OUT, BG))
    assert np.array_equal(spared, seg)
