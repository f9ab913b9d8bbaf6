"""Planar curves with arc length and a curvilinear (s, t) frame.

A Curve is a dense polyline in world xy (metres). s is the arc length from its first
point, t the signed lateral offset, positive to the left of the direction of travel
(normal = tangent rotated by +90 degrees). Road geometry (lanes, paint, crosswalks,
parking) is written in (s, t) and mapped to world xy with `Curve.to_world`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def resample_polyline(points: np.ndarray, step: float) -> np.ndarray:
    """Points at (nearly) equal arc-length spacing <= step, keeping both end points."""
    points = np.asarray(points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / step)), 1)
    q = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(q, s, points[:, 0]), np.interp(q, s, points[:, 1])], axis=1)


@dataclass(frozen=True)
class Curve:
    """A polyline parametrised by arc length."""

    points: np.ndarray  # (N, 2) world xy, N >= 2
    s: np.ndarray  # (N,) cumulative arc length, s[0] = 0
    tangents: np.ndarray  # (N, 2) unit tangents at the points (central differences)

    @staticmethod
    def from_points(points: np.ndarray) -> "Curve":
        p = np.asarray(points, dtype=np.float64)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9])
        p = p[keep]
        if len(p) < 2:
            raise ValueError(f"a curve needs at least 2 distinct points, got {len(p)}")
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        d = np.empty_like(p)
        d[1:-1] = p[2:] - p[:-2]
        d[0], d[-1] = p[1] - p[0], p[-1] - p[-2]
        tangents = d / np.linalg.norm(d, axis=1, keepdims=True)
        return Curve(p, s, tangents)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def frame(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (..., 2) and unit tangents (..., 2) at arc lengths s (clamped to the curve)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        pos = np.stack([np.interp(s, self.s, self.points[:, 0]), np.interp(s, self.s, self.points[:, 1])], -1)
        tan = np.stack([np.interp(s, self.s, self.tangents[:, 0]), np.interp(s, self.s, self.tangents[:, 1])], -1)
        tan /= np.linalg.norm(tan, axis=-1, keepdims=True)
        return pos, tan

    def to_world(self, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(s, t) -> world xy; s and t broadcast together."""
        s, t = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(t, dtype=np.float64))
        pos, tan = self.frame(s)
        normal = np.stack([-tan[..., 1], tan[..., 0]], -1)
        return pos + t[..., None] * normal

    def heading(self, s: np.ndarray) -> np.ndarray:
        _, tan = self.frame(s)
        return np.arctan2(tan[..., 1], tan[..., 0])

    def offset(self, t: float, s0: float = 0.0, s1: float | None = None, step: float = 0.5) -> np.ndarray:
        """(K, 2) polyline at lateral offset t over [s0, s1]."""
        s1 = self.length if s1 is None else s1
        n = max(int(np.ceil(abs(s1 - s0) / step)), 1)
        return self.to_world(np.linspace(s0, s1, n + 1), t)

    def strip(self, s0: float, s1: float, t0: float, t1: float, step: float = 0.25) -> np.ndarray:
        """Outline (K, 2) of the region s in [s0, s1], t in [t0, t1], counter-clockwise, not closed."""
        lo, hi = min(t0, t1), max(t0, t1)
        right = self.offset(lo, s0, s1, step)
        left = self.offset(hi, s1, s0, step)
        return np.concatenate([right, left])

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest (s, t) of points xy (M, 2) on the curve (brute force over segments; M, N small)."""
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        a, b = self.points[:-1], self.points[1:]
        ab = b - a
        L2 = np.maximum((ab**2).sum(1), 1e-18)
        rel = xy[:, None, :] - a[None]
        u = np.clip((rel * ab[None]).sum(-1) / L2[None], 0.0, 1.0)
        foot = a[None] + u[..., None] * ab[None]
        d2 = ((xy[:, None, :] - foot) ** 2).sum(-1)
        k = np.argmin(d2, axis=1)
        idx = np.arange(len(xy))
        s = self.s[k] + u[idx, k] * np.sqrt(L2[k])
        seg_dir = ab[k] / np.sqrt(L2[k])[:, None]
        rel_k = xy - foot[idx, k]
        t = seg_dir[:, 0] * rel_k[:, 1] - seg_dir[:, 1] * rel_k[:, 0]
        return s, t

    def sub(self, s0: float, s1: float, step: float = 0.5) -> "Curve":
        """The piece over [s0, s1] (reversed when s1 < s0), resampled."""
        return Curve.from_points(self.offset(0.0, s0, s1, step))


def rot2(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def hermite(
    p0: np.ndarray, d0: np.ndarray, p1: np.ndarray, d1: np.ndarray, step: float = 0.5, bulge: float = 1.0
) -> np.ndarray:
    """Cubic Hermite curve from p0 (unit direction d0) to p1 (unit direction d1).

    Tangent length 2 c tan(theta / 4) / sin(theta / 2) (c the chord, theta the turn) makes
    the cubic follow a circular arc when one fits; bulge > 1 pushes the middle outward.
    """
    chord = float(np.linalg.norm(p1 - p0))
    theta = float(np.arccos(np.clip(np.dot(d0, d1), -1.0, 1.0)))
    arc = 2.0 * np.tan(theta / 4) / np.sin(theta / 2) if theta > 1e-3 else 1.0
    m0, m1 = d0 * chord * arc * bulge, d1 * chord * arc * bulge
    n = max(int(np.ceil(1.5 * chord / step)), 4)
    u = np.linspace(0.0, 1.0, n + 1)[:, None]
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    return resample_polyline(h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1, step)
