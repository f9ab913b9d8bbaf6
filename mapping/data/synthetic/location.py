"""Build one location of the synthetic world: network, paint, roadside, ground, objects, GT map.

Seeding: every part draws from its own generator seeded by (cfg.seed, location index,
stream), so a location depends only on the config and its index, and changing, say,
the tree density leaves the roads of that location unchanged. Locations with index
>= count - val_count form the val split (the split is geographic: disjoint places).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from engine.sim.scene import GroundSurface, TriangleMeshes
from mapping.data.records import Location, VectorMap
from mapping.data.synthetic.annotation import annotated_map
from mapping.data.synthetic.config import WorldConfig
from mapping.data.synthetic.ground import build_ground
from mapping.data.synthetic.gt import clip_polyline, world_map
from mapping.data.synthetic.markings import Markings, layout_markings
from mapping.data.synthetic.objects import build_static_objects
from mapping.data.synthetic.roads import RoadNetwork, build_network
from mapping.data.synthetic.roadside import Roadside, layout_roadside

_STREAMS = {"roads": 0, "markings": 1, "roadside": 2, "ground": 3, "objects": 4, "annotation": 5}


def stream(cfg: WorldConfig, index: int, name: str | int) -> np.random.Generator:
    """The generator of one part of one location (names above; trips use integers >= 100)."""
    key = _STREAMS[name] if isinstance(name, str) else int(name)
    return np.random.default_rng([cfg.seed & 0xFFFFFFFF, index, key])


@dataclass(frozen=True)
class LocationScene:
    """A location: what the renderer draws, the GT map and what trip planning needs."""

    name: str
    index: int
    split: str  # train / val
    area: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax of the mapped area, world metres
    ground: GroundSurface
    objects: TriangleMeshes  # static: buildings, poles, street lights, trees (world frame)
    map_world: VectorMap  # GT (exact, or as annotated: world.annotation): dividers, ped_crossings (closed, CCW),
    # boundaries; clipped to the area
    centerlines: tuple[np.ndarray, ...]  # (N, 2) lane centres in the driving direction, incl. junction connectors
    network: RoadNetwork
    markings: Markings
    roadside: Roadside

    def record(self, trips: tuple[str, ...]) -> Location:
        return Location(self.name, self.map_world, tuple(trips), self.split)


def location_name(index: int) -> str:
    return f"loc{index:02d}"


def build_location(cfg: WorldConfig, index: int) -> LocationScene:
    """Location `index` of the world described by cfg."""
    if not isinstance(cfg, WorldConfig):
        raise TypeError(f"cfg must be a WorldConfig, got {type(cfg).__name__}")
    if not 0 <= index < cfg.locations.count:
        raise ValueError(f"index must be in [0, world.locations.count = {cfg.locations.count}), got {index}")
    net = build_network(cfg, stream(cfg, index, "roads"))
    marks = layout_markings(cfg, net, stream(cfg, index, "markings"))
    side = layout_roadside(cfg, net, marks, stream(cfg, index, "roadside"))
    ground = build_ground(cfg, net, marks, side, stream(cfg, index, "ground"))
    objects = build_static_objects(side, ground, stream(cfg, index, "objects"))
    if cfg.annotation.enabled:
        gt = annotated_map(marks.dividers, marks.crosswalks, net.surface, net.area, cfg.annotation,
                           stream(cfg, index, "annotation"))
    else:
        gt = world_map(marks.dividers, marks.crosswalks, net.surface, net.area)
    box = net.area_box()
    centres = tuple(p for lane in net.lanes for p in clip_polyline(lane.curve.points, box))
    split = "val" if index >= cfg.locations.count - cfg.locations.val_count else "train"
    return LocationScene(location_name(index), index, split, net.area, ground, objects, gt, centres, net, marks, side)


def build_world(cfg: WorldConfig) -> tuple[LocationScene, ...]:
    return tuple(build_location(cfg, i) for i in range(cfg.locations.count))
