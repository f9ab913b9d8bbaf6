"""Resampling, permutations, cropping and mask splitting (mapping.geometry)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import torch
from scipy import ndimage

from mapping.conventions import BEV, MASK_SPLIT_SHAPE, BevGrid
from mapping.data.records import MapElement, VectorMap
from mapping.geometry import (
    BevMask,
    clip_polygon,
    clip_polyline,
    crop_vector_map,
    grid_for_mask,
    permutations,
    permutations_torch,
    resample_polyline,
    resample_polylines_torch,
    split_by_mask,
    split_element_by_mask,
)

GRID = grid_for_mask(MASK_SPLIT_SHAPE)  # 256 x 128 at 0.234375 m


def _shapely_resample(pts, n):
    line = shapely.LineString(pts)
    return np.array([line.interpolate(d).coords[0] for d in np.linspace(0.0, line.length, n)])


def _observed(points, mask, grid):
    rc = grid.xy_to_pixel(points).astype(int)
    return mask[np.clip(rc[:, 0], 0, grid.height - 1), np.clip(rc[:, 1], 0, grid.width - 1)]


def _cell_xy(grid, r, c):
    """Ego xy of a continuous pixel position (row, col)."""
    return grid.pixel_to_xy(np.array([r, c], dtype=np.float64))


# ----------------------------------------------------------------------------- resampling


def test_resample_matches_shapely_interpolate(rng):
    for _ in range(20):
        pts = rng.normal(size=(int(rng.integers(2, 12)), 2)) * 5
        pts[min(1, len(pts) - 1)] = pts[0]  # a repeated vertex (zero-length segment)
        np.testing.assert_allclose(resample_polyline(pts, 37), _shapely_resample(pts, 37), atol=1e-12)


def test_resample_equal_spacing_keeps_endpoints():
    pts = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])  # length 7
    out = resample_polyline(pts, 8)
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    np.testing.assert_allclose(steps, 1.0, atol=1e-12)
    np.testing.assert_array_equal(out[[0, -1]], pts[[0, -1]])
    np.testing.assert_allclose(out[3], [3.0, 0.0], atol=1e-12)  # the corner at arc length 3 is a sample


def test_resample_closed_ring():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])  # open ring, perimeter 8
    out = resample_polyline(square, 9, closed=True)
    np.testing.assert_array_equal(out[0], out[-1])
    np.testing.assert_allclose(np.linalg.norm(np.diff(out, axis=0), axis=1), 1.0, atol=1e-12)
    stored = np.vstack([square, square[:1]])
    np.testing.assert_allclose(resample_polyline(stored, 9, closed=True), out, atol=1e-12)


def test_resample_zero_length_and_errors():
    np.testing.assert_array_equal(resample_polyline(np.ones((3, 2)), 5), np.ones((5, 2)))
    with pytest.raises(ValueError, match="points"):
        resample_polyline(np.zeros((1, 2)), 5)
    with pytest.raises(ValueError, match="num_points"):
        resample_polyline(np.zeros((3, 2)), 1)
    with pytest.raises(ValueError, match="non-finite"):
        resample_polyline(np.array([[0.0, 0.0], [np.nan, 1.0]]), 5)


def test_resample_torch_matches_numpy_with_counts(rng):
    m, p = 12, 9
    pts = rng.normal(size=(m, p, 2)) * 3
    counts = rng.integers(1, p + 1, size=m)
    out = resample_polylines_torch(torch.from_numpy(pts), 20, torch.from_numpy(counts)).numpy()
    for i in range(m):
        ref = resample_polyline(pts[i, : max(counts[i], 2)], 20) if counts[i] > 1 else np.repeat(pts[i, :1], 20, 0)
        np.testing.assert_allclose(out[i], ref, atol=1e-12)


def test_resample_torch_gradcheck(rng):
    # Piecewise smooth in the points; random points keep the samples away from the breakpoints.
    pts = torch.tensor(rng.normal(size=(3, 5, 2)), dtype=torch.float64, requires_grad=True)
    counts = torch.tensor([5, 3, 4])
    assert torch.autograd.gradcheck(lambda x: resample_polylines_torch(x, 7, counts), (pts,))


# ----------------------------------------------------------------------------- permutations


def test_polyline_permutations():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]])
    perms = permutations(pts, closed=False)
    assert perms.shape == (2, 3, 2)
    np.testing.assert_array_equal(perms[0], pts)
    np.testing.assert_array_equal(perms[1], pts[::-1])


@pytest.mark.parametrize("stored_closed", [True, False])
def test_polygon_permutations(stored_closed):
    ring = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [1.0, 2.0], [0.0, 1.0]])  # 5 distinct vertices
    pts = np.vstack([ring, ring[:1]]) if stored_closed else ring
    perms = permutations(pts, closed=True)
    assert perms.shape == (10, len(pts), 2)
    np.testing.assert_array_equal(perms[0], pts)
    assert len({p.tobytes() for p in perms}) == 10  # all distinct
    for p in perms:
        if stored_closed:
            np.testing.assert_array_equal(p[0], p[-1])
        body = p[:-1] if stored_closed else p
        k = int(np.flatnonzero((ring == body[0]).all(1))[0])
        fwd, bwd = np.roll(ring, -k, 0), np.roll(ring[::-1], -(len(ring) - 1 - k), 0)
        assert np.array_equal(body, fwd) or np.array_equal(body, bwd)  # a rotation of either direction


def test_permutations_torch_matches_numpy(rng):
    length = 6
    lines = rng.normal(size=(3, length, 2))
    rings = rng.normal(size=(2, length - 1, 2))
    rings = np.concatenate([rings, rings[:, :1]], axis=1)
    pts = np.concatenate([lines, rings])
    closed = torch.tensor([False] * 3 + [True] * 2)
    perms, valid = permutations_torch(torch.from_numpy(pts), closed)
    assert perms.shape == (5, 2 * (length - 1), length, 2)
    assert valid.sum(1).tolist() == [2, 2, 2, 10, 10]
    for i in range(5):
        ref = permutations(pts[i], closed=bool(closed[i]))
        np.testing.assert_array_equal(perms[i][valid[i]].numpy(), ref)
    with pytest.raises(ValueError, match="first == last"):
        permutations_torch(torch.from_numpy(lines), torch.ones(3, dtype=torch.bool))


# ----------------------------------------------------------------------------- cropping


def test_clip_polyline_border_and_reentry():
    parts = clip_polyline(np.array([[25.0, 0.0], [35.0, 0.0]]))
    assert len(parts) == 1
    np.testing.assert_allclose(parts[0], [[25.0, 0.0], [30.0, 0.0]])
    # leaves through y = 15 and comes back: two parts, in order, cut exactly on the border
    pts = np.array([[0.0, 10.0], [0.0, 20.0], [5.0, 20.0], [5.0, 10.0], [6.0, 10.0]])
    parts = clip_polyline(pts)
    assert len(parts) == 2
    np.testing.assert_allclose(parts[0], [[0.0, 10.0], [0.0, 15.0]])
    np.testing.assert_allclose(parts[1], [[5.0, 15.0], [5.0, 10.0], [6.0, 10.0]])
    assert clip_polyline(np.array([[40.0, 0.0], [50.0, 0.0]])) == []
    inside = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]])
    np.testing.assert_array_equal(clip_polyline(inside)[0], inside)


def test_clip_polyline_length_matches_shapely(rng):
    box = shapely.box(BEV.x_range[0], BEV.y_range[0], BEV.x_range[1], BEV.y_range[1])
    for _ in range(30):
        pts = rng.uniform([-50, -25], [50, 25], size=(6, 2))
        parts = clip_polyline(pts)
        ours = sum(shapely.LineString(p).length for p in parts)
        assert ours == pytest.approx(shapely.LineString(pts).intersection(box).length, abs=1e-9)
        for p in parts:
            assert BEV.contains(p).all()


def test_clip_polygon_and_crop_vector_map():
    square = np.array([[25.0, -2.0], [35.0, -2.0], [35.0, 2.0], [25.0, 2.0], [25.0, -2.0]])
    rings = clip_polygon(square)
    assert len(rings) == 1
    ring = rings[0]
    np.testing.assert_array_equal(ring[0], ring[-1])
    assert shapely.Polygon(ring).area == pytest.approx(20.0)
    assert shapely.LinearRing(ring).is_ccw
    assert clip_polygon(square + [100.0, 0.0]) == []
    vmap = VectorMap((MapElement(1, square), MapElement(0, np.array([[25.0, 0.0], [35.0, 0.0]]))))
    cropped = crop_vector_map(vmap)
    assert [int(e.cls) for e in cropped.elements] == [1, 0]
    np.testing.assert_allclose(cropped.elements[1].points, [[25.0, 0.0], [30.0, 0.0]])


# ----------------------------------------------------------------------------- mask splitting


def test_grid_for_mask():
    assert grid_for_mask((256, 128)).resolution == pytest.approx(60 / 256)
    assert grid_for_mask((1200, 600)).shape == (1200, 600)
    with pytest.raises(ValueError, match="non-square"):
        grid_for_mask((256, 100))
    with pytest.raises(ValueError, match="BevMask.mask"):
        BevMask(np.ones((10, 10), bool), GRID)


def _line_along_y(x=0.0, n=20):
    return np.stack([np.full(n, x), np.linspace(-12.0, 12.0, n)], axis=1)


def test_line_crossing_masked_band_gives_two_pieces():
    mask = np.ones(GRID.shape, bool)
    mask[:, 60:68] = False  # y in [-0.94, 0.94) m unobserved
    line = _line_along_y()
    pieces = split_element_by_mask(line, False, mask, GRID, num_points=20)
    assert len(pieces) == 2 and not any(p.closed for p in pieces)
    obs = _observed(line, mask, GRID)
    left, right = line[: np.argmin(obs)], line[np.argmin(obs) + np.argmax(obs[np.argmin(obs) :]) :]
    np.testing.assert_allclose(pieces[0].points[[0, -1]], left[[0, -1]])  # ends at the last observed vertex
    np.testing.assert_allclose(pieces[1].points[[0, -1]], right[[0, -1]])
    for p in pieces:
        assert p.points.shape == (20, 2) and _observed(p.points, mask, GRID).all()
    res = split_by_mask(torch.from_numpy(line)[None], torch.tensor([False]), torch.from_numpy(mask), GRID)
    assert res.num_pieces.tolist() == [2] and res.uncut.tolist() == [False]


def test_fully_masked_and_fully_observed():
    line = _line_along_y()
    assert split_element_by_mask(line, False, np.zeros(GRID.shape, bool), GRID) == []
    res = split_by_mask(torch.from_numpy(line)[None], torch.tensor([False]), torch.zeros(GRID.shape, dtype=torch.bool))
    assert res.points.shape == (0, 20, 2) and res.num_pieces.tolist() == [0]
    full = split_element_by_mask(line, False, np.ones(GRID.shape, bool), GRID)
    assert len(full) == 1
    np.testing.assert_allclose(full[0].points, resample_polyline(line, 20), atol=1e-12)


def test_masked_cell_between_observed_vertices_cuts_the_edge():
    # one masked column between two vertices 2 m apart: both vertices are observed, the edge is not
    mask = np.ones(GRID.shape, bool)
    mask[:, 64] = False  # y in [-0.23, 0) m
    line = np.array([[0.0, -3.0], [0.0, -1.0], [0.0, 1.0], [0.0, 3.0], [0.0, 5.0], [0.0, 7.0]])
    assert _observed(line, mask, GRID).all()
    pieces = split_element_by_mask(line, False, mask, GRID, min_points=2)
    assert len(pieces) == 2
    np.testing.assert_allclose(pieces[0].points[[0, -1]], line[[0, 1]])
    np.testing.assert_allclose(pieces[1].points[[0, -1]], line[[2, 5]])


def test_edge_clipping_a_cell_corner_is_detected():
    # cell (10, 10) masked; the first segment cuts its corner along a 0.14 px chord, the second misses it
    mask = np.ones(GRID.shape, bool)
    mask[10, 10] = False
    grazing = np.stack([_cell_xy(GRID, 10.4, 9.5), _cell_xy(GRID, 11.4, 10.5)])
    missing = np.stack([_cell_xy(GRID, 10.6, 9.5), _cell_xy(GRID, 11.6, 10.5)])
    for pts, expect in ((grazing, 0), (missing, 1)):
        assert len(split_element_by_mask(pts, False, mask, GRID, min_points=2)) == expect
        res = split_by_mask(torch.from_numpy(pts)[None], torch.tensor([False]), torch.from_numpy(mask), min_points=2)
        assert res.num_pieces.tolist() == [expect]


def _ring(n=12, centre=(0.0, 0.0), radius=4.0):
    ang = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.asarray(centre) + radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return np.vstack([ring, ring[:1]])  # stored closed


def test_uncut_polygon_stays_closed():
    ring = _ring()
    pieces = split_element_by_mask(ring, True, np.ones(GRID.shape, bool), GRID)
    assert len(pieces) == 1 and pieces[0].closed
    np.testing.assert_array_equal(pieces[0].points[0], pieces[0].points[-1])
    res = split_by_mask(torch.from_numpy(ring)[None], torch.tensor([True]), torch.ones(GRID.shape, dtype=torch.bool))
    assert res.closed.tolist() == [True] and res.uncut.tolist() == [True]
    np.testing.assert_allclose(res.points[0].numpy(), pieces[0].points, atol=1e-12)


def test_cut_polygon_becomes_polylines_and_wraps_the_start():
    ring = _ring()  # vertex 0 at (4, 0), counter-clockwise
    mask = np.ones(GRID.shape, bool)
    mask[:, :64] = False  # y > 0 unobserved: vertices 1..5 masked
    pieces = split_element_by_mask(ring, True, mask, GRID)
    assert len(pieces) == 1 and not pieces[0].closed
    obs = _observed(ring[:-1], mask, GRID)
    assert obs.tolist() == [True] + [False] * 5 + [True] * 6
    # the run starts after the masked edge 5 -> 6 and wraps past vertex 0: vertices 6..11, 0
    np.testing.assert_allclose(pieces[0].points[0], ring[6])
    np.testing.assert_allclose(pieces[0].points[-1], ring[0])
    closed_again = split_element_by_mask(ring, True, mask, GRID, reclose_cut_polygons=True)
    assert closed_again[0].closed
    np.testing.assert_array_equal(closed_again[0].points[0], closed_again[0].points[-1])
    # two masked bands cut the ring into two polylines
    mask[:, :] = True
    mask[120:136] = False  # x in [-1.9, 1.9) m
    assert len(split_element_by_mask(ring, True, mask, GRID)) == 2


def test_short_runs_dropped():
    mask = np.ones(GRID.shape, bool)
    mask[:, 60:68] = False
    ys = np.array([-4.0, -3.0, -2.0, 0.0, 0.5, 2.0, 3.0, 4.0, 5.0])  # 3 observed, 2 masked, 4 observed
    line = np.stack([np.zeros_like(ys), ys], axis=1)
    pieces = split_element_by_mask(line, False, mask, GRID)  # L_m = 4
    assert len(pieces) == 1
    np.testing.assert_allclose(pieces[0].points[[0, -1]], line[[5, 8]])
    assert len(split_element_by_mask(line, False, mask, GRID, min_points=3)) == 2


def test_points_outside_the_grid_are_unobserved():
    line = np.stack([np.linspace(20.0, 40.0, 20), np.zeros(20)], axis=1)  # leaves the range at x = 30
    (piece,) = split_element_by_mask(line, False, np.ones(GRID.shape, bool), GRID)
    assert piece.points[:, 0].max() <= 30.0
    on_border = np.array([[-30.0, -15.0], [-30.0, 0.0], [-30.0, 15.0], [-20.0, 15.0]])  # the closed range counts
    assert len(split_element_by_mask(on_border, False, np.ones(GRID.shape, bool), GRID)) == 1


def _random_case(rng, grid, m=24, length=20):
    noise = ndimage.gaussian_filter(rng.normal(size=grid.shape), 6)
    mask = noise > np.quantile(noise, rng.uniform(0.1, 0.7))
    pts, closed = [], []
    for i in range(m):
        if i % 3 == 0:
            ang = np.sort(rng.uniform(0, 2 * np.pi, length - 1))
            ring = rng.uniform([-25, -12], [25, 12]) + rng.uniform(1, 6) * np.stack([np.cos(ang), np.sin(ang)], 1)
            last = ring[:1] if i % 2 == 0 else ring[-1:] + 0.3  # stored closed, or an open ring
            pts.append(np.vstack([ring, last]))
            closed.append(True)
        else:
            pts.append(rng.uniform([-35, -17], [35, 17]) + rng.normal(size=(length, 2)).cumsum(0) * 1.5)
            closed.append(False)
    return np.stack(pts), np.array(closed), mask


@pytest.mark.parametrize("reclose", [False, True])
def test_batched_split_matches_reference(device, rng, reclose):
    dev = torch.device(device)
    for _ in range(12):
        pts, closed, mask = _random_case(rng, GRID)
        res = split_by_mask(
            torch.from_numpy(pts).to(dev),
            torch.from_numpy(closed).to(dev),
            torch.from_numpy(mask).to(dev),
            GRID,
            reclose_cut_polygons=reclose,
        )
        ref = [
            (i, s)
            for i, (p, c) in enumerate(zip(pts, closed))
            for s in split_element_by_mask(p, bool(c), mask, GRID, reclose_cut_polygons=reclose)
        ]
        assert res.source.tolist() == [i for i, _ in ref]
        assert res.closed.tolist() == [s.closed for _, s in ref]
        if ref:
            # float64 on both sides; differences are summation-order rounding
            np.testing.assert_allclose(res.points.cpu().numpy(), np.stack([s.points for _, s in ref]), atol=1e-9)
        assert res.num_pieces.tolist() == np.bincount([i for i, _ in ref], minlength=len(pts)).tolist()


def test_split_with_a_stack_of_masks_equals_one_split_per_mask(device, rng):
    # every decoder layer's predictions of every sample in one call: mask_index picks each row's mask
    dev = torch.device(device)
    cases = [_random_case(rng, GRID, m=9) for _ in range(3)]
    masks = torch.from_numpy(np.stack([c[2] for c in cases])).to(dev)
    order = rng.permutation(27)  # rows of the three cases interleaved
    pts = torch.from_numpy(np.concatenate([c[0] for c in cases])[order]).to(dev)
    closed = torch.from_numpy(np.concatenate([c[1] for c in cases])[order]).to(dev)
    index = torch.from_numpy(np.repeat(np.arange(3), 9)[order]).to(dev)
    res = split_by_mask(pts, closed, masks, GRID, mask_index=index)
    pieces = []
    for row in range(27):
        one = split_by_mask(pts[row : row + 1], closed[row : row + 1], masks[int(index[row])], GRID)
        pieces.append(one.points)
        assert int(res.num_pieces[row]) == len(one.points) and bool(res.uncut[row]) == bool(one.uncut[0])
    assert res.source.tolist() == np.repeat(np.arange(27), res.num_pieces.cpu().numpy()).tolist()
    assert (res.num_pieces >= 2).any() and (res.num_pieces == 0).any()  # cut, and fully masked, rows
    torch.testing.assert_close(res.points, torch.cat(pieces), rtol=0, atol=0)  # same arithmetic per row
    with pytest.raises(ValueError, match="mask_index"):
        split_by_mask(pts, closed, masks, GRID, mask_index=torch.full((27,), 3, device=dev))
    with pytest.raises(ValueError, match="stack"):
        split_by_mask(pts, closed, masks[0], GRID, mask_index=index)


def test_batched_split_float32_gradient_and_empty(device):
    dev = torch.device(device)
    mask = torch.ones(GRID.shape, dtype=torch.bool, device=dev)
    mask[:, 60:68] = False
    pts = torch.tensor(_line_along_y(), dtype=torch.float32, device=dev)[None].requires_grad_(True)
    res = split_by_mask(pts, torch.tensor([False], device=dev), mask)
    assert res.points.dtype == torch.float32 and res.points.shape == (2, 20, 2)
    res.points.sum().backward()  # the resampling is differentiable in the predicted points
    assert pts.grad is not None and torch.isfinite(pts.grad).all() and pts.grad.abs().sum() > 0
    empty = split_by_mask(torch.zeros((0, 20, 2), device=dev), torch.zeros(0, dtype=torch.bool, device=dev), mask)
    assert empty.points.shape == (0, 20, 2) and empty.num_pieces.shape == (0,)


def test_batched_split_normalized_coordinates(rng):
    from mapping.conventions import denormalize_points, normalize_points

    pts, closed, mask = _random_case(rng, GRID, m=9)
    metres = split_by_mask(torch.from_numpy(pts), torch.from_numpy(closed), torch.from_numpy(mask), GRID)
    uv = torch.from_numpy(normalize_points(pts, GRID))
    res = split_by_mask(uv, torch.from_numpy(closed), torch.from_numpy(mask), GRID, normalized=True)
    assert res.source.tolist() == metres.source.tolist() and len(res.source) > 0
    np.testing.assert_allclose(denormalize_points(res.points.numpy(), GRID), metres.points.numpy(), atol=1e-9)


def test_split_validation():
    pts = torch.zeros((2, 20, 2), dtype=torch.float64)
    with pytest.raises(ValueError, match="does not match"):
        split_by_mask(pts, torch.zeros(2, dtype=torch.bool), torch.ones((256, 128), dtype=torch.bool), BevGrid())
    with pytest.raises(TypeError, match="bool"):
        split_by_mask(pts, torch.zeros(2, dtype=torch.bool), torch.ones((256, 128)))
    with pytest.raises(ValueError, match="closed"):
        split_by_mask(pts, torch.zeros(3, dtype=torch.bool), torch.ones((256, 128), dtype=torch.bool))
    with pytest.raises(ValueError, match="min_points"):
        split_by_mask(pts, torch.zeros(2, dtype=torch.bool), torch.ones((256, 128), dtype=torch.bool), min_points=1)
