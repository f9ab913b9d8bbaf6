import numpy as np
import pytest

from engine.recon.field import build_surfel_grid, group_trips


def _poses(xy, yaw, z=0.0):
    p = np.tile(np.eye(4), (len(xy), 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    p[:, 0, 0], p[:, 0, 1], p[:, 1, 0], p[:, 1, 1] = c, -s, s, c
    p[:, :2, 3] = xy
    p[:, 2, 3] = z
    return p


def test_grid_keeps_cells_within_linf_radius():
    xy = np.stack([np.linspace(0, 20, 25), np.zeros(25)], 1)
    g = build_surfel_grid(_poses(xy, np.zeros(25), z=1.5), spacing=0.25, radius=2.0)
    centres = g.means[:, :2]
    assert np.all(np.abs(centres[:, 1]) <= 2.0 + 1e-6)
    assert centres[:, 0].min() >= -2.0 - 1e-6 and centres[:, 0].max() <= 22.0 + 1e-6
    # the full strip is covered: (22+2) / 0.25 x 4 / 0.25 cells
    assert g.num_surfels == 24 * 4 * 16
    np.testing.assert_allclose(g.means[:, 2], 1.5)
    np.testing.assert_allclose(g.quats, np.tile([1, 0, 0, 0], (g.num_surfels, 1)), atol=1e-6)


def test_neighbours_are_grid_neighbours():
    xy = np.array([[0.0, 0.0], [3.0, 3.0]])
    g = build_surfel_grid(_poses(xy, np.zeros(2)), spacing=0.5, radius=1.0)
    for k, d in enumerate(((1, 0), (-1, 0), (0, 1), (0, -1))):
        has = g.neighbours[:, k] >= 0
        np.testing.assert_array_equal(g.cell[g.neighbours[has, k]] - g.cell[has], np.tile(d, (has.sum(), 1)))
    assert (g.neighbours < 0).any()  # border cells lack some


def test_orientation_and_z_follow_nearest_pose_plane():
    p = _poses(np.array([[0.0, 0.0]]), np.array([0.0]), z=2.0)
    pitch = 0.1  # nose up: the ground rises ahead
    r = np.array([[np.cos(pitch), 0, -np.sin(pitch)], [0, 1, 0], [np.sin(pitch), 0, np.cos(pitch)]])
    p[0, :3, :3] = r
    g = build_surfel_grid(p, spacing=0.5, radius=2.0)
    np.testing.assert_allclose(g.means[:, 2], 2.0 + np.tan(pitch) * g.means[:, 0], atol=1e-5)


def test_long_trip_scales_with_area():
    t = np.linspace(0, np.pi, 400)
    xy = np.stack([100 * np.cos(t), 100 * np.sin(t)], 1)  # a 314 m arc over a 200 x 100 m box
    g = build_surfel_grid(_poses(xy, t + np.pi / 2), spacing=0.05, radius=7.0)
    area = g.num_surfels * 0.05**2
    # an axis-aligned L-inf square sweeps a strip 2r (|cos| + |sin|) wide: 4/pi on average over a half circle
    strip = 314 * 14 * 4 / np.pi
    assert 0.95 * strip < area < 1.1 * strip  # the strip, not the 200 x 107 m bounding box (3.7x more)


def test_group_trips_by_proximity_and_split():
    line = lambda y: np.stack([np.linspace(0, 50, 20), np.full(20, y)], 1)  # noqa: E731
    traj = {"a": line(0), "b": line(5), "c": line(200), "d": line(2)}
    splits = {"a": "train", "b": "train", "c": "train", "d": "val"}
    assert group_trips(traj, splits, distance=10) == [["a", "b"], ["c"], ["d"]]
    assert group_trips(traj, splits, distance=10, max_trips=1) == [["a"], ["b"], ["c"], ["d"]]
    with pytest.raises(ValueError, match="spacing"):
        build_surfel_grid(_poses(line(0), np.zeros(20)), spacing=0)
