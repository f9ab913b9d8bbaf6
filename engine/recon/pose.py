"""Per-trip rigid pose correction of a multi-trip reconstruction (recon.pose_correction).

Trips recorded on different days disagree by a few decimetres and a fraction of a degree
(GNSS / INS): fused into one surfel field they blur thin paint and double curbs. Each trip
k gets a rigid correction T_k of its recorded frame, optimised jointly with the surfels:

    T_k(X) = R_z(yaw_k) (X - p_k) + p_k + (dx_k, dy_k, dz_k)

about the pivot p_k (the trip's mean camera position on the ground, so yaw does not swing
far points), applied to every camera of trip k: camera_to_world' = T_k camera_to_world.
Rendering the surfels X with that camera equals rendering T_k^-1(X) with the recorded one,
which is what a step does (means and rotations moved; the rasteriser's gradients reach
(dx, dy, yaw, dz) through autograd). Trip 0 is the gauge (fixed at the identity): only
relative poses are observable. A trip's LiDAR returns live in its recorded frame, so with
the correction on each trip keeps its own LiDAR z targets and its views compare z - dz_k
with them (the LiDAR fixes each trip's height relative to the field).

They start from a registration of the trips' ground class maps (engine.recon.pose_register:
metres of error lie outside the images' gradient basin), move after pose_start of the steps
(the field has structure by then) and use their own Adam groups (metres and radians per step:
pose_lr_xy, pose_lr_yaw, pose_lr_z).
Keyframe BEVs are rendered at the corrected poses. Frames: the reconstruction's local world
frame (metres, z up), poses 4x4 float64 (numpy) or float32 (torch).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


@dataclass(frozen=True)
class TripLayout:
    """Which trip each view and LiDAR point of a reconstruction belongs to."""

    view_trip: np.ndarray  # (V,) int trip index of each view, in 0 .. T-1
    pivots: np.ndarray  # (T, 2) float64 local-frame trip centres (mean camera position)
    lidar_trip: np.ndarray | None = None  # (Q,) int trip of each LiDAR point given to make_reconstruction

    @property
    def num_trips(self) -> int:
        return int(len(self.pivots))

    def __post_init__(self) -> None:
        v = np.asarray(self.view_trip)
        if v.ndim != 1 or not np.issubdtype(v.dtype, np.integer) or (v < 0).any() or (v >= self.num_trips).any():
            raise ValueError(f"view_trip must be (V,) ints in [0, {self.num_trips}), got {v.shape} {v.dtype}")


def _quat_z(yaw: torch.Tensor) -> torch.Tensor:
    """(4,) w x y z of a rotation by yaw about z."""
    half = 0.5 * yaw
    zero = torch.zeros_like(half)
    return torch.stack([torch.cos(half), zero, zero, torch.sin(half)])


def _quat_mul(q: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """Hamilton product q r; q (4,), r (M, 4), w x y z."""
    w1, x1, y1, z1 = q
    w2, x2, y2, z2 = r.unbind(-1)
    return torch.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], dim=-1)


class TripPoses(nn.Module):
    """Corrections (dx, dy, yaw, dz) of T trips; trip 0 fixed. Parameters: xy (T, 2) m, yaw (T,) rad, z (T,) m."""

    def __init__(self, pivots: np.ndarray, device: str | torch.device = "cpu"):
        super().__init__()
        p = np.asarray(pivots, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2:
            raise ValueError(f"pivots must be (T >= 2, 2) trip centres, got {p.shape}")
        f32 = dict(dtype=torch.float32, device=device)
        self.register_buffer("pivots", torch.as_tensor(p, **f32))
        free = torch.ones(len(p), **f32)
        free[0] = 0.0  # the gauge
        self.register_buffer("free", free)
        self.xy = nn.Parameter(torch.zeros((len(p), 2), **f32))
        self.yaw = nn.Parameter(torch.zeros(len(p), **f32))
        self.z = nn.Parameter(torch.zeros(len(p), **f32))

    @property
    def num_trips(self) -> int:
        return int(self.yaw.shape[0])

    def delta(self, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """((2,) dxy, () yaw, () dz) of trip k (zero for trip 0, whose gradients are then zero too)."""
        f = self.free[k]
        return self.xy[k] * f, self.yaw[k] * f, self.z[k] * f

    def to_trip(self, k: int, means: torch.Tensor, quats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Surfels (M, 3) / (M, 4) moved by T_k^-1: rendered with trip k's recorded cameras they look as the
        field does through its corrected cameras."""
        dxy, yaw, dz = self.delta(k)
        c, s = torch.cos(yaw), torch.sin(yaw)
        p = self.pivots[k]
        rel = means[:, :2] - p - dxy
        xy = torch.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], dim=1) + p  # R^T rel + p
        out = torch.cat([xy, (means[:, 2] - dz)[:, None]], dim=1)
        return out, _quat_mul(_quat_z(-yaw), quats)

    def matrices(self) -> np.ndarray:
        """(T, 4, 4) float64 T_k (local frame), for corrected keyframe poses: T_k @ ego_to_local."""
        return correction_matrices(self.pivots.detach().cpu().numpy(), self.values())

    def initialise(self, values: np.ndarray) -> None:
        """Set (T, 4) (dx, dy, yaw, dz) per trip (trip 0's are ignored: the gauge)."""
        v = torch.as_tensor(np.asarray(values), dtype=torch.float32, device=self.yaw.device)
        if v.shape != (self.num_trips, 4):
            raise ValueError(f"values must be ({self.num_trips}, 4), got {tuple(v.shape)}")
        with torch.no_grad():
            self.xy.copy_(v[:, :2])
            self.yaw.copy_(v[:, 2])
            self.z.copy_(v[:, 3])

    def values(self) -> np.ndarray:
        """(T, 4) float64 (dx, dy, yaw, dz) per trip."""
        with torch.no_grad():
            f = self.free[:, None]
            v = torch.cat([self.xy * f, (self.yaw * self.free)[:, None], (self.z * self.free)[:, None]], dim=1)
        return v.double().cpu().numpy()


def correction_matrices(pivots: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(T, 4, 4) float64 T_k from (T, 2) pivots and (T, 4) (dx, dy, yaw, dz)."""
    pivots, values = np.asarray(pivots, dtype=np.float64), np.asarray(values, dtype=np.float64)
    out = np.tile(np.eye(4), (len(values), 1, 1))
    for k, ((px, py), (dx, dy, yaw, dz)) in enumerate(zip(pivots, values)):
        c, s = np.cos(yaw), np.sin(yaw)
        out[k, :2, :2] = [[c, -s], [s, c]]
        out[k, :2, 3] = np.array([px, py]) + np.array([dx, dy]) - out[k, :2, :2] @ np.array([px, py])
        out[k, 2, 3] = dz
    return out
