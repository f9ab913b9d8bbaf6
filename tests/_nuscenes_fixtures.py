"""A tiny synthetic world simulated to disk and exported as nuScenes (shared by the nuScenes tests)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from hydra import compose, initialize_config_dir

from mapping.configs import register_configs, to_dataclass
from mapping.data.nuscenes_export import export_world
from mapping.data.simulate import simulate_world
from mapping.data.store import WorldStore
from mapping.data.synthetic import LocationScene, WorldConfig, build_location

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
