"""What lies beyond the curb: sidewalk, driveways, buildings, poles, street lights and trees (layout only).

World frame, metres. Offsets are measured outward from a road's curb line along the
road's normal: curb band [0, curb_width), sidewalk [curb_width, curb_width +
sidewalk_width), then terrain with building lots set back from the sidewalk.
Objects are placed per road side with rejection tests against the carriageway,
crosswalks, driveways and each other, so they never stand on the road.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Point, Polygon

from mapping.data.synthetic.config import WorldConfig
from mapping.data.synthetic.markings import Markings
from mapping.data.synthetic.roads import Road, RoadNetwork


@dataclass(frozen=True)
class Building:
    footprint: np.ndarray  # (4, 2) world xy, counter-clockwise
    height: float


@dataclass(frozen=True)
class Pole:
    position: np.ndarray  # (2,)
    height: float
    street_light: bool
    towards_road: float  # rad, heading of a street light's arm


@dataclass(frozen=True)
class Tree:
    position: np.ndarray  # (2,)
    trunk_height: float
    crown_radius: float
    in_sidewalk: bool  # stands in a tree pit (terrain patch) cut into the sidewalk


@dataclass(frozen=True)
class Roadside:
    curb_height: float
    curb_width: float
    sidewalk_width: float
    driveways: tuple[np.ndarray, ...]  # (K, 2) from the curb line into the lot
    curb_cuts: tuple[np.ndarray, ...]  # (K, 2) zones with a lowered curb (driveway mouths and crosswalk ends)
    buildings: tuple[Building, ...]
    poles: tuple[Pole, ...]
    trees: tuple[Tree, ...]
    parking_gaps: tuple[tuple[int, int, float, float], ...]  # (road, side, s0, s1) kept free of parked cars


def _sides(road: Road):
    """(side, t of the curb line, outward sign): side 0 right of the centreline, 1 left."""
    hr, hl = road.half_widths
    return ((0, -hr, -1.0), (1, hl, 1.0))


def _slots(rng, s0: float, s1: float, spacing) -> list[float]:
    out, s = [], s0 + rng.uniform(0.0, spacing[1])
    while s < s1:
        out.append(s)
        s += rng.uniform(*spacing)
    return out


def _driveways(cfg, net: RoadNetwork, rng, sidewalk: float, keep_out) -> tuple[list, list, list]:
    rs = cfg.roadside
    drives, cuts, gaps = [], [], []
    for road in net.roads:
        s0, s1 = road.span()
        s0, s1 = s0 + 6.0, s1 - 6.0  # clear of crosswalks and stop lines
        for side, t_edge, out in _sides(road):
            n = int(rng.poisson(rs.driveways_per_100m * max(s1 - s0, 0.0) / 100.0))
            for s in sorted(rng.uniform(s0, s1, size=n)):
                w = rng.uniform(*rs.driveway_width)
                depth = rs.curb_width + sidewalk + rng.uniform(*rs.driveway_length)
                lot = Polygon(road.curve.strip(s - w / 2, s + w / 2, t_edge + out * 0.5, t_edge + out * depth))
                strip = Polygon(road.curve.strip(s - w / 2, s + w / 2, t_edge - out * 0.02, t_edge + out * depth))
                if not lot.is_valid or lot.intersects(net.surface) or any(strip.intersects(k) for k in keep_out):
                    continue
                keep_out.append(strip.buffer(1.0))
                drives.append(np.asarray(strip.exterior.coords)[:-1])
                ramp = road.curve.strip(s - w / 2, s + w / 2, t_edge - out * 0.02, t_edge + out * (rs.curb_width + rs.curb_cut_ramp))
                cuts.append(ramp)
                gaps.append((road.index, side, s - w / 2 - 1.0, s + w / 2 + 1.0))
    return drives, cuts, gaps


def _buildings(cfg, net: RoadNetwork, rng, sidewalk: float, keep_out) -> list[Building]:
    ob, curb = cfg.objects, cfg.roadside.curb_width
    clear = net.surface.buffer(curb + sidewalk + 0.3)
    shapely.prepare(clear)
    taken: list[Polygon] = []
    out = []
    for road in net.roads:
        for side, t_edge, sign in _sides(road):
            s = rng.uniform(0.0, ob.building_gap[1])
            while s < road.length:
                front = rng.uniform(*ob.building_frontage)
                gap = rng.uniform(*ob.building_gap)
                if rng.random() < ob.building_prob:
                    mid = s + front / 2
                    p, tan = road.curve.frame(np.array(mid))
                    nrm = np.array([-tan[1], tan[0]]) * sign
                    near = abs(t_edge) + curb + sidewalk + rng.uniform(*ob.building_setback)
                    depth = rng.uniform(*ob.building_depth)
                    base = p + nrm * near
                    corners = np.array([base - tan * front / 2, base + tan * front / 2,
                                        base + tan * front / 2 + nrm * depth, base - tan * front / 2 + nrm * depth])
                    poly = shapely.geometry.polygon.orient(Polygon(corners), 1.0)
                    if not (clear.intersects(poly) or any(poly.intersects(k) for k in keep_out)
                            or any(poly.distance(t) < 0.5 for t in taken)):
                        taken.append(poly)
                        out.append(Building(np.asarray(poly.exterior.coords)[:-1], float(rng.uniform(*ob.building_height))))
                s += front + gap
    return out


def _poles_and_trees(cfg, net, rng, sidewalk, keep_out, buildings, crosswalks) -> tuple[list, list]:
    ob, curb = cfg.objects, cfg.roadside.curb_width
    houses = [Polygon(b.footprint) for b in buildings]
    walks = [Polygon(c).buffer(1.5) for c in crosswalks]
    poles, trees, used = [], [], []

    def free(pt: Point, radius: float) -> bool:
        if net.surface.distance(pt) < curb + 0.2 or any(k.contains(pt) for k in keep_out + walks):
            return False
        if any(h.distance(pt) < radius for h in houses):
            return False
        return all(pt.distance(u) > max(radius, 1.0) for u in used)

    for road in net.roads:
        s0, s1 = road.span()
        for side, t_edge, sign in _sides(road):
            for s in _slots(rng, s0, s1, ob.pole_spacing):
                pt = Point(road.curve.to_world(np.array(s), np.array(t_edge + sign * (curb + 0.5))))
                if free(pt, 0.5):
                    light = bool(rng.random() < ob.street_light_prob)
                    inward = float(road.curve.heading(np.array(s))) - sign * np.pi / 2
                    poles.append(Pole(np.array(pt.coords[0]), float(rng.uniform(*ob.pole_height)), light, inward))
                    used.append(pt)
            for s in _slots(rng, s0, s1, ob.tree_spacing):
                if rng.random() >= ob.tree_prob:
                    continue
                crown = float(rng.uniform(*ob.crown_radius))
                in_walk = sidewalk >= 3.0 and rng.random() < 0.5
                off = curb + sidewalk - 0.8 if in_walk else curb + sidewalk + rng.uniform(0.8, 0.8 + crown)
                pt = Point(road.curve.to_world(np.array(s), np.array(t_edge + sign * off)))
                if free(pt, crown):
                    trees.append(Tree(np.array(pt.coords[0]), float(rng.uniform(*ob.trunk_height)), crown, in_walk))
                    used.append(pt)
    return poles, trees


def layout_roadside(cfg: WorldConfig, net: RoadNetwork, marks: Markings, rng: np.random.Generator) -> Roadside:
    rs = cfg.roadside
    sidewalk = float(rng.uniform(*rs.sidewalk_width))
    curb_h = float(rng.uniform(*rs.curb_height))
    keep_out = [Polygon(c).buffer(0.5) for c in marks.curb_cuts]
    drives, cuts, gaps = _driveways(cfg, net, rng, sidewalk, keep_out)
    buildings = _buildings(cfg, net, rng, sidewalk, keep_out)
    poles, trees = _poles_and_trees(cfg, net, rng, sidewalk, keep_out, buildings, marks.crosswalks)
    return Roadside(
        curb_h, rs.curb_width, sidewalk, tuple(drives), tuple(cuts) + tuple(marks.curb_cuts),
        tuple(buildings), tuple(poles), tuple(trees), tuple(gaps),
    )
