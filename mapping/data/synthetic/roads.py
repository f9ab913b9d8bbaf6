"""The road network of a location: intersections, roads, the carriageway polygon and the lane graph.

World frame, metres. The mapped area is [xmin, xmax] x [ymin, ymax] centred on the
origin. Intersections sit on a jittered grid; inner roads join grid neighbours
(straight, or bowed with zero lateral slope at both ends), outer roads ("arms")
leave the area (straight, or with one circular bend) and end 15 m beyond it.

Right-hand traffic. A road's centreline runs from nodes[0] to nodes[1]; the lanes
driving along it (direction +1) lie to its right (t < 0), lane 0 next to the centre
line; an optional parking strip lies between the outermost lane and the curb. The
carriageway is the union of the road strips and junction cores, closed with the
curb corner radius so junction corners get fillets.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Point, Polygon

from mapping.data.synthetic.config import WorldConfig
from mapping.data.synthetic.curves import Curve, hermite, resample_polyline, rot2

ARM_OVERSHOOT = 15.0  # outer roads end this far outside the area, so clipping gives clean cuts
CENTRELINE_STEP = 0.5
MIN_FREE_LENGTH = 20.0  # m of road between two junctions: crosswalks, stop lines and dividers must fit
CONNECTOR_CLEARANCE = 1.3  # m from a connector to the curb: half a car's width plus lateral wander


@dataclass(frozen=True)
class Road:
    index: int
    nodes: tuple[int, int]  # start and end node; -1: an open end outside the area
    curve: Curve  # centreline from nodes[0] to nodes[1]
    lanes: int  # per direction
    lane_width: float
    parking: tuple[bool, bool]  # parking strip on the (right, left) side of the centreline
    parking_width: float
    mouth: tuple[float, float] = (0.0, 0.0)  # clear of the junction beyond s = mouth[0] and s = L - mouth[1]

    @property
    def length(self) -> float:
        return self.curve.length

    @property
    def half_widths(self) -> tuple[float, float]:
        """(right, left) distance from the centreline to the curb."""
        base = self.lanes * self.lane_width
        return base + self.parking[0] * self.parking_width, base + self.parking[1] * self.parking_width

    def lane_offset(self, direction: int, k: int) -> float:
        """t of lane k's centre for traffic along (+1) or against (-1) the centreline."""
        return -direction * (k + 0.5) * self.lane_width

    def polygon(self) -> Polygon:
        r, l = self.half_widths
        return Polygon(self.curve.strip(0.0, self.length, -r, l, step=CENTRELINE_STEP))

    def cross_section(self, s: float, margin: float = 0.0) -> LineString:
        r, l = self.half_widths
        return LineString(self.curve.to_world(np.array([s, s]), np.array([-r - margin, l + margin])))

    def span(self) -> tuple[float, float]:
        """s range outside the junctions (open ends run to the end of the road)."""
        return self.mouth[0], self.length - self.mouth[1]


@dataclass(frozen=True)
class Junction:
    node: int
    position: np.ndarray  # (2,)
    polygon: Polygon  # carriageway between the arm mouths
    arms: tuple[tuple[int, int], ...]  # (road index, end: 0 = start, 1 = end)


@dataclass(frozen=True)
class Lane:
    index: int
    curve: Curve  # centre of the lane in the direction of travel
    road: int  # -1 for a junction connector
    direction: int  # +1 along the road's centreline, -1 against, 0 connector
    lane: int  # 0 next to the centre line
    successors: tuple[int, ...]
    turn: str = ""  # connectors: straight / left / right
    junction: int = -1  # node of a connector


@dataclass(frozen=True)
class RoadNetwork:
    area: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax
    nodes: np.ndarray  # (K, 2)
    roads: tuple[Road, ...]
    junctions: tuple[Junction, ...]
    lanes: tuple[Lane, ...]
    surface: Polygon | MultiPolygon  # carriageway incl. parking strips, extends beyond the area
    corner_radius: float

    def area_box(self) -> Polygon:
        return shapely.box(*self.area)


def _uniform(rng: np.random.Generator, pair: tuple[float, float]) -> float:
    return float(rng.uniform(pair[0], pair[1]))


def _layout_nodes(cfg: WorldConfig, rng: np.random.Generator, area: tuple[float, ...]) -> np.ndarray:
    nx, ny = cfg.roads.grid
    axes = []
    for n, lo, hi in ((nx, area[0], area[2]), (ny, area[1], area[3])):
        gaps = rng.uniform(*cfg.roads.block_length, size=max(n - 1, 0))
        coords = np.concatenate([[0.0], np.cumsum(gaps)])
        coords = coords - coords.mean() + 0.5 * (lo + hi)
        if n > 1 and (coords[0] - lo < 25.0 or hi - coords[-1] < 25.0):
            raise ValueError(
                f"world.roads.block_length: {n} intersections spaced {cfg.roads.block_length} m do not fit "
                f"world.locations.size {cfg.locations.size} with 25 m to the border"
            )
        axes.append(coords)
    gx, gy = np.meshgrid(axes[0], axes[1], indexing="ij")
    nodes = np.stack([gx.ravel(), gy.ravel()], 1)  # node id = i * ny + j
    return nodes + rng.uniform(-1, 1, size=nodes.shape) * cfg.roads.node_jitter


def _bow(a: np.ndarray, b: np.ndarray, amplitude: float) -> np.ndarray:
    u = np.linspace(0.0, 1.0, max(int(np.linalg.norm(b - a) / 0.25), 8) + 1)[:, None]
    d = (b - a) / np.linalg.norm(b - a)
    n = np.array([-d[1], d[0]])
    return resample_polyline(a + u * (b - a) + amplitude * np.sin(np.pi * u) ** 2 * n, CENTRELINE_STEP)


def _arm(start: np.ndarray, angle: float, bend: float, radius: float, straight: float, area) -> np.ndarray:
    """Straight for `straight` m, then an arc of `bend` rad and `radius` m, then straight out of the area."""
    d = np.array([np.cos(angle), np.sin(angle)])
    pts = [start, start + straight * d]
    if abs(bend) > 1e-6:
        n = np.array([-d[1], d[0]]) * np.sign(bend)
        centre = pts[-1] + radius * n
        phis = np.linspace(0.0, abs(bend), max(int(radius * abs(bend) / 0.5), 2) + 1)[1:]
        rel0 = pts[-1] - centre
        for phi in phis:
            pts.append(centre + rot2(np.sign(bend) * phi) @ rel0)
        d = rot2(bend) @ d
    # continue straight until ARM_OVERSHOOT beyond the area box
    far = 4.0 * max(area[2] - area[0], area[3] - area[1])
    exit_line = LineString([pts[-1], pts[-1] + far * d])
    box = shapely.box(*area)
    cut = exit_line.intersection(box)
    run = cut.length if not cut.is_empty else 0.0
    pts.append(pts[-1] + (run + ARM_OVERSHOOT) * d)
    return resample_polyline(np.array(pts), CENTRELINE_STEP)


def _outer_directions(i: int, j: int, nx: int, ny: int) -> list[float]:
    dirs = []
    if i == 0:
        dirs.append(np.pi)
    if i == nx - 1:
        dirs.append(0.0)
    if j == 0:
        dirs.append(-np.pi / 2)
    if j == ny - 1:
        dirs.append(np.pi / 2)
    return dirs


def _centrelines(cfg: WorldConfig, rng: np.random.Generator, nodes: np.ndarray, area) -> list[tuple]:
    """[(start node, end node, straight points, curved points or None)]."""
    rc = cfg.roads
    nx, ny = rc.grid
    out = []
    for i in range(nx):
        for j in range(ny):
            a = i * ny + j
            for b in ([(i + 1) * ny + j] if i + 1 < nx else []) + ([a + 1] if j + 1 < ny else []):
                pa, pb = nodes[a], nodes[b]
                straight = resample_polyline(np.stack([pa, pb]), CENTRELINE_STEP)
                curved = None
                if rng.random() < rc.curve_prob:
                    length = float(np.linalg.norm(pb - pa))
                    amp = min(_uniform(rng, rc.curve_offset), length**2 / (2 * np.pi**2 * rc.min_curve_radius))
                    curved = _bow(pa, pb, amp * rng.choice([-1.0, 1.0]))
                out.append((a, b, straight, curved))
    keeper = int(rng.integers(len(nodes)))
    degree = np.zeros(len(nodes), int)
    for a, b, *_ in out:
        degree[a] += 1
        degree[b] += 1
    for i in range(nx):
        for j in range(ny):
            a = i * ny + j
            dirs = _outer_directions(i, j, nx, ny)
            keep = []
            for k, base in enumerate(dirs):
                left = degree[a] + len(dirs) - k - 1 + len(keep)  # arms if this one is dropped
                if a != keeper and left >= 3 and rng.random() < rc.arm_drop_prob:
                    continue
                keep.append(base)
            degree[a] += len(keep)
            for base in keep:
                angle = base + np.deg2rad(rng.uniform(-rc.arm_tilt, rc.arm_tilt))
                straight = _arm(nodes[a], angle, 0.0, 0.0, 0.0, area)
                curved = None
                if rng.random() < rc.curve_prob:
                    bend = np.deg2rad(_uniform(rng, rc.arm_bend_angle)) * rng.choice([-1.0, 1.0])
                    radius = rng.uniform(1.0, 2.5) * max(rc.min_curve_radius, 40.0)
                    curved = _arm(nodes[a], angle, bend, radius, rng.uniform(22.0, 32.0), area)
                out.append((a, -1, straight, curved))
    return out


def _conflicts(roads: list[Road], k: int, nodes: np.ndarray, clearance: float) -> bool:
    """Road k overlaps a road it does not share a node with, or a neighbour away from their junction."""
    pk = roads[k].polygon()
    for m, other in enumerate(roads):
        if m == k:
            continue
        shared = set(roads[k].nodes) & set(other.nodes) - {-1}
        po = other.polygon()
        if shared:
            node = nodes[shared.pop()]
            reach = 2.5 * max(*roads[k].half_widths, *other.half_widths) + 10.0
            if pk.difference(Point(node).buffer(reach)).distance(po.difference(Point(node).buffer(reach))) < clearance:
                return True
        elif pk.distance(po) < clearance:
            return True
    return False


def _make_roads(cfg: WorldConfig, rng: np.random.Generator, nodes: np.ndarray, area) -> list[Road]:
    rc = cfg.roads
    specs = _centrelines(cfg, rng, nodes, area)
    roads = []
    for idx, (a, b, straight, curved) in enumerate(specs):
        lanes = int(rng.integers(rc.lanes_per_direction[0], rc.lanes_per_direction[1] + 1))
        parking = (bool(rng.random() < rc.parking_prob), bool(rng.random() < rc.parking_prob))
        pts = curved if curved is not None else straight
        roads.append(
            Road(idx, (a, b), Curve.from_points(pts), lanes, _uniform(rng, rc.lane_width), parking, rc.parking_width)
        )
    # sidewalks, buildings and a little air between roads that do not meet
    clearance = 2 * (cfg.roadside.curb_width + cfg.roadside.sidewalk_width[1]) + 4.0
    for k, (_, _, straight, curved) in enumerate(specs):
        if curved is not None and _conflicts(roads, k, nodes, clearance):
            roads[k] = dataclasses.replace(roads[k], curve=Curve.from_points(straight))
    for k in range(len(roads)):
        if _conflicts(roads, k, nodes, clearance):
            raise ValueError(
                "world.roads.block_length: roads too close for their width "
                f"(lanes {rc.lanes_per_direction}, lane_width {rc.lane_width}); increase block_length"
            )
    return roads


def _surface(roads: list[Road], nodes: np.ndarray, radius: float) -> Polygon | MultiPolygon:
    parts = [r.polygon() for r in roads]
    for n in range(len(nodes)):
        ends = [(r, 0.0 if r.nodes[0] == n else r.length) for r in roads if n in r.nodes]
        if len(ends) < 2:
            continue
        pts = []
        for r, s in ends:
            hw = max(r.half_widths)
            sec = r.cross_section(min(hw, r.length / 2) if s == 0.0 else max(r.length - hw, r.length / 2))
            pts.extend(sec.coords)
        parts.append(shapely.MultiPoint(pts).convex_hull)
    union = shapely.union_all(parts)
    closed = union.buffer(radius, quad_segs=16).buffer(-radius, quad_segs=16)
    return shapely.make_valid(closed.simplify(0.01))


def _mouths(roads: list[Road], nodes: np.ndarray, radius: float) -> list[Road]:
    out = list(roads)
    for n in range(len(nodes)):
        arms = [(r.index, 0 if r.nodes[0] == n else 1) for r in roads if n in r.nodes]
        for idx, end in arms:
            others = [roads[i].polygon() for i, _ in arms if i != idx]
            road = out[idx]
            if not others:
                continue
            blocker = shapely.union_all(others).buffer(radius + 0.5)
            shapely.prepare(blocker)
            mouth = None
            for d in np.arange(0.0, road.length / 2, 0.25):
                s = d if end == 0 else road.length - d
                if not blocker.intersects(road.cross_section(s, margin=0.3)):
                    mouth = d
                    break
            if mouth is None:
                raise ValueError(f"world.roads.block_length: road {idx} is too short to leave its junction")
            m = list(road.mouth)
            m[end] = float(mouth)
            out[idx] = dataclasses.replace(road, mouth=(m[0], m[1]))
    for road in out:
        if road.length - sum(road.mouth) < MIN_FREE_LENGTH:
            raise ValueError(
                f"world.roads.block_length: road {road.index} between junctions keeps only "
                f"{road.length - sum(road.mouth):.1f} m outside them (need {MIN_FREE_LENGTH} m); increase block_length"
            )
    return out


def _junctions(roads: list[Road], nodes: np.ndarray, surface) -> list[Junction]:
    out = []
    for n in range(len(nodes)):
        arms = tuple((r.index, 0 if r.nodes[0] == n else 1) for r in roads if n in r.nodes)
        if len(arms) < 3:
            continue
        pts = []
        for idx, end in arms:
            r = roads[idx]
            pts.extend(r.cross_section(r.mouth[0] if end == 0 else r.length - r.mouth[1]).coords)
        poly = shapely.MultiPoint(pts).convex_hull.intersection(surface)
        if isinstance(poly, MultiPolygon):
            poly = max(poly.geoms, key=lambda g: g.area)
        out.append(Junction(n, nodes[n].copy(), poly, arms))
    return out


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def _connector(a: Curve, b: Curve, inner) -> Curve | None:
    """A junction connector from lane a's end to lane b's start that keeps a car on the carriageway."""
    pa, ta = a.frame(a.length)
    pb, tb = b.frame(0.0)
    for bulge in (1.0, 1.15, 1.3, 1.5):
        pts = hermite(pa, ta, pb, tb, bulge=bulge)
        if shapely.contains_xy(inner, pts[:, 0], pts[:, 1]).all():
            return Curve.from_points(pts)
    return None


def _lanes(roads: list[Road], junctions: list[Junction], surface) -> list[Lane]:
    inner = surface.buffer(-min(CONNECTOR_CLEARANCE, 0.45 * min(r.lane_width for r in roads)))
    shapely.prepare(inner)
    lanes: list[dict] = []
    for r in roads:
        s0, s1 = r.span()
        for direction in (1, -1):
            for k in range(r.lanes):
                t = r.lane_offset(direction, k)
                pts = r.curve.offset(t, s0, s1) if direction == 1 else r.curve.offset(t, s1, s0)
                lanes.append(dict(curve=Curve.from_points(pts), road=r.index, direction=direction, lane=k, succ=[]))
    by_key = {(d["road"], d["direction"], d["lane"]): i for i, d in enumerate(lanes)}
    for j in junctions:
        # incoming: lanes whose end is at this node; outgoing: lanes that start there
        incoming = [(idx, 1 if end == 1 else -1) for idx, end in j.arms]
        outgoing = [(idx, 1 if end == 0 else -1) for idx, end in j.arms]
        for r_in, d_in in incoming:
            for r_out, d_out in outgoing:
                if r_out == r_in:
                    continue  # no U-turns
                n_in, n_out = roads[r_in].lanes, roads[r_out].lanes
                first_out = lanes[by_key[(r_out, d_out, 0)]]["curve"]
                last_in = lanes[by_key[(r_in, d_in, 0)]]["curve"]
                delta = _wrap(first_out.heading(0.0) - last_in.heading(last_in.length))
                if abs(delta) > np.deg2rad(150):
                    continue
                turn = "straight" if abs(delta) < np.deg2rad(35) else ("left" if delta > 0 else "right")
                pairs = {
                    "straight": [(k, min(k, n_out - 1)) for k in range(n_in)],
                    "left": [(0, 0)],
                    "right": [(n_in - 1, n_out - 1)],
                }[turn]
                for k_in, k_out in pairs:
                    a, b = by_key[(r_in, d_in, k_in)], by_key[(r_out, d_out, k_out)]
                    ca, cb = lanes[a]["curve"], lanes[b]["curve"]
                    conn = _connector(ca, cb, inner)
                    if conn is None:
                        continue  # this turn does not fit the corner: not allowed from this lane
                    lanes.append(dict(curve=conn, road=-1, direction=0, lane=k_in, succ=[b], turn=turn, junction=j.node))
                    lanes[a]["succ"].append(len(lanes) - 1)
    return [
        Lane(i, d["curve"], d["road"], d["direction"], d["lane"], tuple(d["succ"]), d.get("turn", ""), d.get("junction", -1))
        for i, d in enumerate(lanes)
    ]


def build_network(cfg: WorldConfig, rng: np.random.Generator) -> RoadNetwork:
    """The road network of one location, drawn from rng."""
    sx, sy = cfg.locations.size
    area = (-sx / 2, -sy / 2, sx / 2, sy / 2)
    nodes = _layout_nodes(cfg, rng, area)
    roads = _make_roads(cfg, rng, nodes, area)
    radius = _uniform(rng, cfg.roads.corner_radius)
    surface = _surface(roads, nodes, radius)
    roads = _mouths(roads, nodes, radius)
    junctions = _junctions(roads, nodes, surface)
    lanes = _lanes(roads, junctions, surface)
    return RoadNetwork(area, nodes, tuple(roads), tuple(junctions), tuple(lanes), surface, radius)
