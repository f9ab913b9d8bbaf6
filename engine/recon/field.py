"""The surfel meshgrid: one flat Gaussian surfel per grid cell near the trajectory(ies).

World frame, metres, z up. Cell (ix, iy) has its centre at
origin + ((ix + 0.5) * spacing, (iy + 0.5) * spacing). Cells are kept when an ego
position lies within `radius` in the L-infinity norm (the pose raster dilated by a
square, as in RoGS), so memory scales with the kept area: cells are enumerated per
block of the bounding box that a dilated pose touches, never over the whole box.

Each surfel takes z and orientation from its nearest ego pose (xy distance);
quaternions are (w, x, y, z), rotating the surfel's local frame (tangent u, v and
normal n = local z) into the world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

_BLOCK = 64  # cells per block side when enumerating kept cells


@dataclass(frozen=True)
class SurfelGrid:
    """Initial surfel meshgrid (numpy, float32 unless noted)."""

    origin: np.ndarray  # (2,) float64 world xy of cell (0, 0)'s lower corner
    spacing: float  # metres between surfel centres
    cell: np.ndarray  # (N, 2) int32 (ix, iy) grid indices, sorted by (iy, ix)
    means: np.ndarray  # (N, 3) world centres; z from the nearest pose
    quats: np.ndarray  # (N, 4) wxyz, the nearest pose's orientation
    neighbours: np.ndarray  # (N, 4) int64 index of the +x, -x, +y, -y neighbour, -1 if absent

    @property
    def num_surfels(self) -> int:
        return int(len(self.cell))


def _rotation_to_quat_wxyz(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions, w >= 0."""
    m = rot
    t = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    w = np.sqrt(np.maximum(0.0, 1.0 + t)) / 2
    x = np.sqrt(np.maximum(0.0, 1.0 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2])) / 2
    y = np.sqrt(np.maximum(0.0, 1.0 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2])) / 2
    z = np.sqrt(np.maximum(0.0, 1.0 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2])) / 2
    x = np.copysign(x, m[..., 2, 1] - m[..., 1, 2])
    y = np.copysign(y, m[..., 0, 2] - m[..., 2, 0])
    z = np.copysign(z, m[..., 1, 0] - m[..., 0, 1])
    q = np.stack([w, x, y, z], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _kept_cells(xy: np.ndarray, origin: np.ndarray, spacing: float, radius: float, size: np.ndarray) -> np.ndarray:
    """(K, 2) int64 cells within L-inf `radius` of any position in xy (P, 2)."""
    tree = cKDTree(xy)
    nblocks = (size + _BLOCK - 1) // _BLOCK
    # blocks touched by a dilated pose square
    lo = np.floor((xy - radius - origin) / (spacing * _BLOCK)).astype(np.int64)
    hi = np.floor((xy + radius - origin) / (spacing * _BLOCK)).astype(np.int64)
    lo, hi = np.clip(lo, 0, nblocks - 1), np.clip(hi, 0, nblocks - 1)
    blocks = set()
    for (bx0, by0), (bx1, by1) in zip(lo, hi):
        for bx in range(bx0, bx1 + 1):
            for by in range(by0, by1 + 1):
                blocks.add((by, bx))
    local = np.stack(np.meshgrid(np.arange(_BLOCK), np.arange(_BLOCK), indexing="xy"), axis=-1).reshape(-1, 2)
    kept = []
    for by, bx in sorted(blocks):
        cells = local + np.array([bx * _BLOCK, by * _BLOCK])
        cells = cells[(cells[:, 0] < size[0]) & (cells[:, 1] < size[1])]
        centres = origin + (cells + 0.5) * spacing
        d, _ = tree.query(centres, k=1, p=np.inf, distance_upper_bound=radius + 1e-9)
        kept.append(cells[np.isfinite(d)])
    cells = np.concatenate(kept) if kept else np.zeros((0, 2), np.int64)
    order = np.lexsort((cells[:, 0], cells[:, 1]))
    return cells[order]


def _grid_neighbours(cell: np.ndarray, width: int) -> np.ndarray:
    key = cell[:, 1].astype(np.int64) * width + cell[:, 0]
    out = np.full((len(cell), 4), -1, dtype=np.int64)
    for k, (dx, dy) in enumerate(((1, 0), (-1, 0), (0, 1), (0, -1))):
        nx, ny = cell[:, 0] + dx, cell[:, 1] + dy
        valid = (nx >= 0) & (nx < width) & (ny >= 0)
        nkey = ny.astype(np.int64) * width + nx
        pos = np.clip(np.searchsorted(key, nkey), 0, len(key) - 1)
        hit = valid & (key[pos] == nkey)
        out[hit, k] = pos[hit]
    return out


def nearest_pose_plane_z(ego_to_world: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((M,) z, (M,) index of the nearest pose) at world xy (M, 2): height of the nearest (xy) pose's
    ground plane, the plane through the ego origin normal to the ego z axis (the surfels' initial z)."""
    poses = np.asarray(ego_to_world, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    _, nearest = cKDTree(poses[:, :2, 3]).query(xy, k=1)
    pose = poses[nearest]
    normal = pose[:, :3, 2]
    d = xy - pose[:, :2, 3]
    z = pose[:, 2, 3] - (normal[:, 0] * d[:, 0] + normal[:, 1] * d[:, 1]) / np.maximum(normal[:, 2], 1e-3)
    return z, nearest


def build_surfel_grid(ego_to_world: np.ndarray, spacing: float = 0.05, radius: float = 7.0) -> SurfelGrid:
    """Surfel meshgrid along one or several trajectories.

    ego_to_world: (P, 4, 4) poses of every trip in the group, in one world frame.
    """
    poses = np.asarray(ego_to_world, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"ego_to_world must be (P>0, 4, 4) poses, got {poses.shape}")
    if not spacing > 0 or not radius > 0:
        raise ValueError(f"spacing and radius must be > 0, got spacing={spacing}, radius={radius}")
    xy = poses[:, :2, 3]
    origin = np.floor((xy.min(0) - radius) / spacing) * spacing - spacing
    size = np.ceil((xy.max(0) + radius - origin) / spacing).astype(np.int64) + 2
    cells = _kept_cells(xy, origin, spacing, radius, size)
    centres = origin + (cells + 0.5) * spacing
    z, nearest = nearest_pose_plane_z(poses, centres)
    means = np.concatenate([centres, z[:, None]], axis=1).astype(np.float32)
    quats = _rotation_to_quat_wxyz(poses[nearest, :3, :3]).astype(np.float32)
    neighbours = _grid_neighbours(cells, int(size[0]))
    return SurfelGrid(origin, float(spacing), cells.astype(np.int32), means, quats, neighbours)


def group_trips(
    trajectories: dict[str, np.ndarray], splits: dict[str, str], distance: float = 20.0, max_trips: int = 50
) -> list[list[str]]:
    """Trips whose trajectories come within `distance` of each other form a group.

    trajectories: trip token -> (P, 2 or 3) world positions; splits: trip -> split. Trips
    of different splits never share a group (validation stays apart from training);
    groups larger than max_trips are cut into chunks of at most max_trips, keeping
    trips that touch each other together where possible (breadth-first order).
    """
    tokens = sorted(trajectories)
    for t in tokens:
        if t not in splits:
            raise ValueError(f"splits has no entry for trip {t!r}")
    trees = {t: cKDTree(np.asarray(trajectories[t])[:, :2]) for t in tokens}
    adj: dict[str, list[str]] = {t: [] for t in tokens}
    for i, a in enumerate(tokens):
        for b in tokens[i + 1 :]:
            if splits[a] != splits[b]:
                continue
            if trees[a].count_neighbors(trees[b], distance) > 0:
                adj[a].append(b)
                adj[b].append(a)
    seen: set[str] = set()
    groups = []
    for t in tokens:
        if t in seen:
            continue
        order, queue = [], [t]
        seen.add(t)
        while queue:
            cur = queue.pop(0)
            order.append(cur)
            for n in sorted(adj[cur]):
                if n not in seen:
                    seen.add(n)
                    queue.append(n)
        groups.extend(order[i : i + max_trips] for i in range(0, len(order), max_trips))
    return groups
