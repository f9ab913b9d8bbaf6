"""The geometric coverage estimate: the reconstruction's L-inf corridor seen from each keyframe's BEV range."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.labels.coverage_estimate import (
    CoverageComparison, TripTrack, corridor_coverage, coverage_shares, estimate_coverage, histogram,
)  # fmt: skip


def _poses(xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), (len(xy), 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
    out[:, :2, 3] = xy
    return out


def _straight(angle: float, length: float = 200.0, step: float = 0.5) -> np.ndarray:
    s = np.arange(-length / 2, length / 2 + 1e-9, step)
    d = np.array([np.cos(angle), np.sin(angle)])
    return _poses(s[:, None] * d, np.full(len(s), angle))


def test_a_straight_drive_covers_its_corridor_and_diagonals_cover_more():
    # along a world axis: the 14 m band across the 30 m range over all 60 m: 14 / 30 = 46.7 %
    poses = _straight(0.0)
    mid = poses[len(poses) // 2][None]
    assert corridor_coverage([poses], mid, 7.0)[0] == pytest.approx(14.0 / 30.0, abs=0.01)
    # at 45 deg to the world axes the L-inf square reaches 7 sqrt(2) m sideways: 19.8 / 30
    diag = _straight(np.pi / 4)
    assert corridor_coverage([diag], diag[len(diag) // 2][None], 7.0)[0] == pytest.approx(14 * 2**0.5 / 30, abs=0.01)
    # the trip's first keyframe sees only the corridor ahead: half the range's length
    start = poses[:1]
    assert corridor_coverage([poses], start, 7.0)[0] == pytest.approx(14.0 / 30.0 * (30 + 7) / 60, abs=0.01)
    with pytest.raises(ValueError, match="radius must be > 0"):
        corridor_coverage([poses], mid, 0.0)


def test_a_turn_and_a_second_trip_add_coverage():
    s = np.arange(0.0, 60.0, 0.5)
    leg_a = np.stack([s - 60.0, np.zeros_like(s)], 1)  # along +x up to the junction at the origin
    leg_b = np.stack([np.zeros_like(s), s], 1)  # then a left turn along +y
    turn = _poses(np.concatenate([leg_a, leg_b]), np.concatenate([np.zeros(len(s)), np.full(len(s), np.pi / 2)]))
    at_turn = _poses(np.array([[0.0, 0.0]]), np.array([np.pi / 4]))
    straight = corridor_coverage([turn[: len(s)]], at_turn, 7.0)[0]
    assert corridor_coverage([turn], at_turn, 7.0)[0] > straight + 0.1
    other = _straight(np.pi / 2)  # a second trip across the same junction
    a = TripTrack("a", "loc", "train", turn, ("a-k0", "a-k1"), np.array([len(s) - 20, len(turn) - 10]))  # 10 m before the junction
    b = TripTrack("b", "loc", "train", other, ("b-k0",), np.array([len(other) // 2]))
    far = TripTrack("c", "loc", "val", _straight(0.0) + np.array([0, 0, 0, 0])[None, None], ("c-k0",), np.array([0]))
    est = estimate_coverage([a, b, far], radius=7.0, group_distance=20.0)
    assert est.tokens == ("a-k0", "a-k1", "b-k0", "c-k0") and est.splits == ("train", "train", "train", "val")
    assert est.multi_groups == 2  # the val trip never joins the train trips' group
    assert (est.multi[:3] >= est.single[:3] - 1e-12).all() and est.multi[3] == est.single[3]
    assert est.multi[0] > est.single[0] + 0.05
    assert est.select("val").tolist() == [False, False, False, True] and est.select("all").all()
    with pytest.raises(ValueError, match="keyframe_index must hold one frame index"):
        TripTrack("x", "loc", "train", turn, ("k",), np.array([len(turn)]))


def test_shares_histogram_and_comparison():
    v = np.array([0.1, 0.35, 0.5, 0.9])
    s = coverage_shares(v)
    assert s["n"] == 4 and s[">=0.3"] == 0.75 and s[">=0.5"] == 0.5 and s["mean"] == pytest.approx(0.4625)
    assert histogram(v).tolist() == [0, 1, 0, 1, 0, 1, 0, 0, 0, 1] and histogram(np.array([1.0]))[-1] == 1
    c = CoverageComparison.of({"a": 0.4, "b": 0.6, "x": 0.5}, {"a": 0.36, "b": 0.54})
    assert c.n == 2 and c.ratio == pytest.approx(0.9) and c.correlation == pytest.approx(1.0)
    assert c.mean_abs_error == pytest.approx(0.0, abs=1e-12) and c.estimate_over_real == 1.0
    with pytest.raises(ValueError, match="share no keyframe"):
        CoverageComparison.of({"a": 0.4}, {"b": 0.3})
