"""Static objects of a location as TriangleMeshes: buildings, poles, street lights, trees.

World frame, metres. Every object stands on the ground surface (ground_height_at);
buildings are sunk 0.3 m below their lowest footprint corner so no gap shows on
sloped ground. Labels: building 27, pole 85, street light 84, vegetation 64 (trunk and
crown are separate objects, both vegetation, with their own colours).
"""

from __future__ import annotations

import numpy as np

from engine.sim.scene import GroundSurface, TriangleMeshes, ground_height_at
from mapping.data.synthetic.meshes import BUILDING, POLE, STREET_LIGHT, VEGETATION, MeshBuilder, blob, box, prism
from mapping.data.synthetic.roadside import Roadside

_FACADES = np.array([[182, 160, 135], [150, 140, 128], [200, 195, 185], [120, 80, 65], [170, 175, 180], [110, 105, 100]], float)


def _building(mb: MeshBuilder, ground: GroundSurface, fp: np.ndarray, height: float, rng) -> None:
    z0 = float(ground_height_at(ground, fp).min()) - 0.3
    edge = fp[1] - fp[0]
    yaw = float(np.arctan2(edge[1], edge[0]))
    length, width = float(np.linalg.norm(edge)), float(np.linalg.norm(fp[2] - fp[1]))
    centre = fp.mean(axis=0)
    parts = [box((centre[0], centre[1], z0 + (height + 0.3) / 2), (length, width, height + 0.3), yaw)]
    colour = _FACADES[rng.integers(len(_FACADES))] * rng.uniform(0.85, 1.1)
    mb.add(parts, BUILDING, colour)


def _pole(mb: MeshBuilder, ground: GroundSurface, pole, rng) -> None:
    x, y = pole.position
    z0 = float(ground_height_at(ground, pole.position)) - 0.1
    parts = [prism((x, y, z0), 0.1, pole.height + 0.1, sides=8)]
    if pole.street_light:
        arm = float(rng.uniform(1.5, 2.5))
        d = np.array([np.cos(pole.towards_road), np.sin(pole.towards_road)])
        mid = np.array([x, y]) + d * arm / 2
        top = z0 + pole.height
        parts.append(box((mid[0], mid[1], top - 0.1), (arm, 0.1, 0.1), pole.towards_road))
        head = np.array([x, y]) + d * (arm - 0.3)
        parts.append(box((head[0], head[1], top - 0.25), (0.6, 0.3, 0.15), pole.towards_road))
    label = STREET_LIGHT if pole.street_light else POLE
    mb.add(parts, label, np.array([105, 108, 110]) * rng.uniform(0.8, 1.2))


def _tree(mb: MeshBuilder, ground: GroundSurface, tree, rng) -> None:
    x, y = tree.position
    z0 = float(ground_height_at(ground, tree.position)) - 0.1
    r_trunk = 0.08 + 0.05 * tree.crown_radius
    mb.add([prism((x, y, z0), r_trunk, tree.trunk_height + 0.4, sides=6)], VEGETATION,
           np.array([92, 70, 50]) * rng.uniform(0.8, 1.2))  # fmt: skip
    r = tree.crown_radius
    centre = (x, y, z0 + tree.trunk_height + 0.8 * r)
    radii = (r * rng.uniform(0.85, 1.15), r * rng.uniform(0.85, 1.15), r * rng.uniform(0.8, 1.1))
    mb.add([blob(centre, radii, rng)], VEGETATION, np.array([58, 92, 40]) * rng.uniform(0.75, 1.25))


def build_static_objects(side: Roadside, ground: GroundSurface, rng: np.random.Generator) -> TriangleMeshes:
    mb = MeshBuilder()
    for b in side.buildings:
        _building(mb, ground, b.footprint, b.height, rng)
    for p in side.poles:
        _pole(mb, ground, p, rng)
    for t in side.trees:
        _tree(mb, ground, t, rng)
    return mb.build()
