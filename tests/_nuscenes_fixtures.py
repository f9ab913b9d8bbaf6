"""A tiny synthetic world simulated to disk and exported as nuScenes (shared by the nuScenes tests)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from hydra import compose, initialize_config_dir

from mapping.configs import register_configs, to_dataclass
from mapping.data.nuscenes.export import export_world
from mapping.data.simulate import simulate_world
from mapping.data.store import WorldStore
from mapping.conventions import BEV, MapClass
from mapping.data.nuscenes.maps import BOUNDARY_INSET_M
from mapping.data.records import VectorMap
from mapping.data.synthetic import LocationScene, WorldConfig, build_location, gt_in_ego, planar_pose

CONF = str(Path(__file__).resolve().parents[1] / "conf")


@dataclass(frozen=True)
class Exported:
    cfg: WorldConfig
    store: WorldStore  # the synthetic world
    location: LocationScene
    root: Path  # nuScenes dataroot
    manifest: dict
    offset: np.ndarray  # (2,) nuScenes global xy = world xy + offset

    def synthetic_frame(self, sample_token: str):
        """(trip, frame) of the synthetic world behind a nuScenes sample token."""
        frame_token = self.manifest["samples"][sample_token]
        for trip in self.store.trips():
            for f in trip.frames:
                if f.token == frame_token:
                    return trip, f
        raise KeyError(sample_token)


def tiny_world_config(*overrides: str) -> WorldConfig:
    register_configs()
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["world=tiny", *overrides])
    return to_dataclass(cfg.world, WorldConfig)


def export_tiny(tmp: Path, **kwargs) -> Exported:
    cfg = tiny_world_config()
    store = simulate_world(cfg, tmp / "data", device="cpu", progress=False)
    manifest = export_world(store, tmp / "nuscenes", **kwargs)
    return Exported(cfg, store, build_location(cfg, 0), tmp / "nuscenes", manifest, np.asarray(manifest["offset"]))


def dense(points: np.ndarray, step: float = 0.1) -> np.ndarray:
    """Points along a polyline at most `step` apart (vertices included)."""
    pts = [points[:1]]
    for a, b in zip(points[:-1], points[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        pts.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(pts)


def far_from(a: list[np.ndarray], b: list[np.ndarray], keep) -> float:
    """Largest distance from a dense point of a (where keep) to the polylines of b."""
    if not a:
        return 0.0
    pts = np.concatenate([dense(p) for p in a])
    pts = pts[keep(pts)]
    if not len(pts):
        return 0.0
    if not b:
        return np.inf
    lines = shapely.MultiLineString([p for p in b])
    return float(max(lines.distance(shapely.Point(p)) for p in pts))


def gt_gaps(ex: Exported, sample_token: str, map_ego: VectorMap, edge_margin: float = 1e-3) -> tuple[dict, int]:
    """How far a nuScenes sample's GT is from the synthetic truth of its frame: ({class name: (largest distance
    of a GT point to the truth, of a truth point to the GT)}, number of truth elements compared).

    Points within edge_margin of the location's mapped area are left out (the world map is cut there,
    the exported map expansion is not), for boundaries also those within the MapTR inset of the BEV edge.
    """
    _, frame = ex.synthetic_frame(sample_token)
    truth = gt_in_ego(ex.location, frame.ego_to_world_true)
    world_from_ego = planar_pose(frame.ego_to_world_true)
    xmin, ymin, xmax, ymax = ex.location.area

    def in_area(pts):
        w = pts @ world_from_ego[:2, :2].T + world_from_ego[:2, 2]
        m = edge_margin
        return (w[:, 0] > xmin + m) & (w[:, 0] < xmax - m) & (w[:, 1] > ymin + m) & (w[:, 1] < ymax - m)

    def away_from_bev_edge(pts, d=BOUNDARY_INSET_M + edge_margin):
        return (np.abs(pts[:, 0]) < BEV.x_range[1] - d) & (np.abs(pts[:, 1]) < BEV.y_range[1] - d) & in_area(pts)

    gaps, n = {}, 0
    for cls in MapClass:
        got = [e.points for e in map_ego.of_class(cls)]
        want = [e.points for e in truth.of_class(cls)]
        keep = away_from_bev_edge if cls == MapClass.BOUNDARY else in_area
        gaps[cls.name] = (far_from(got, want, keep), far_from(want, got, keep))
        n += len(want)
    return gaps, n
