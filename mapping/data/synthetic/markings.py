"""Road paint and the map elements it defines.

World frame, metres; outlines are (K, 2) world xy, counter-clockwise, not closed.
Along each road (curvilinear s along the centreline, t to its left):

  junction mouth | crosswalk setback | zebra | 1 m | stop line | dividers ... (mirrored at the far end)

Dividers (centre line between the directions, lane lines between same-direction
lanes) run between the two stop-line positions, never inside a junction; their GT
polyline covers the painted extent exactly (a dashed line starts and ends with a
dash). A crosswalk's GT polygon is the outline of its stripes. Stop lines, arrows,
text and manholes are painted on the road but are not map elements.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon

from mapping.data.synthetic.config import WorldConfig
from mapping.data.synthetic.roads import Road, RoadNetwork
from mapping.semantics.taxonomy import fine_id

DASHED, SOLID = fine_id("marking--continuous--dashed"), fine_id("marking--continuous--solid")
ZEBRA = fine_id("marking--discrete--crosswalk-zebra")
STOP_LINE = fine_id("marking--discrete--stop-line")
TEXT = fine_id("marking--discrete--text")
MANHOLE = fine_id("object--manhole")
ARROWS = {
    frozenset({"left"}): fine_id("marking--discrete--arrow--left"),
    frozenset({"right"}): fine_id("marking--discrete--arrow--right"),
    frozenset({"straight"}): fine_id("marking--discrete--arrow--straight"),
    frozenset({"straight", "left"}): fine_id("marking--discrete--arrow--split-left"),
    frozenset({"straight", "right"}): fine_id("marking--discrete--arrow--split-right"),
}
ARROW_OTHER = fine_id("marking--discrete--arrow--other")
STOP_GAP = 1.0  # between the zebra and the stop line
ARROW_LENGTH = 5.0  # road arrows are elongated so they read in perspective
ARROW_CLEARANCE = 0.35  # m from an arrow to its lane's edge: half the widest paint (0.1) and a gap
TEXT_LENGTH = 2.4


@dataclass(frozen=True)
class PaintPolygon:
    label: int  # fine id
    outline: np.ndarray  # (K, 2) world xy
    yellow: bool = False


@dataclass(frozen=True)
class TextMark:
    text: str
    centre: np.ndarray  # (2,) world xy
    heading: float  # rad, driving direction (the top of the letters points this way)
    length: float  # m along the driving direction
    width: float  # m across


@dataclass(frozen=True)
class Markings:
    paint: tuple[PaintPolygon, ...]
    texts: tuple[TextMark, ...]
    dividers: tuple[np.ndarray, ...]  # GT polylines (N, 2)
    crosswalks: tuple[np.ndarray, ...]  # GT outlines (K, 2), counter-clockwise, not closed
    curb_cuts: tuple[np.ndarray, ...]  # zones (K, 2) where the curb is lowered for pedestrians
    approach: np.ndarray  # (R, 2) per road and end (start, end): distance from that end to where dividers begin


@dataclass(frozen=True)
class _Style:
    paint_width: float
    dash: float
    gap: float
    centre_gap: float


def _u(rng: np.random.Generator, pair) -> float:
    return float(rng.uniform(pair[0], pair[1]))


def _dash_intervals(s0: float, s1: float, dash: float, gap: float) -> list[tuple[float, float]]:
    """Dashes over [s0, s1], stretched slightly so the first starts at s0 and the last ends at s1."""
    length = s1 - s0
    if length <= dash:
        return [(s0, s1)] if length > 0 else []
    n = max(int(round((length + gap) / (dash + gap))), 1)
    period = (length + gap) / n
    d = period * dash / (dash + gap)
    return [(s0 + k * period, s0 + k * period + d) for k in range(n)]


def _line_paint(road: Road, t: float, pieces, label: int, style: _Style, yellow: bool) -> list[PaintPolygon]:
    hw = style.paint_width / 2
    return [PaintPolygon(label, road.curve.strip(a, b, t - hw, t + hw, step=0.5), yellow) for a, b in pieces if b - a > 0.05]


def _is_junction_end(road: Road, end: int) -> bool:
    return road.nodes[end] >= 0 and road.mouth[end] > 0


def _arm_end(road: Road, rng, cfg: WorldConfig, style: _Style, end: int, out: dict) -> float:
    """Paint a junction end (crosswalk, stop line); return the distance from that end where dividers start."""
    mk, curb_w = cfg.markings, cfg.roadside.curb_width
    if not _is_junction_end(road, end):
        return 0.0
    L, (hr, hl) = road.length, road.half_widths
    d = road.mouth[end]
    to_s = (lambda x: x) if end == 0 else (lambda x: L - x)
    if rng.random() < mk.crosswalk_prob:
        a, b = d + _u(rng, mk.crosswalk_setback), 0.0
        b = a + _u(rng, mk.crosswalk_width)
        stripe, gap = _u(rng, mk.zebra_stripe), _u(rng, mk.zebra_gap)
        span = hr + hl - 0.5
        n = max(int((span + gap) // (stripe + gap)), 1)
        t0 = -hr + 0.25 + 0.5 * (span - (n * stripe + (n - 1) * gap))
        sa, sb = sorted((to_s(a), to_s(b)))
        for k in range(n):
            lo = t0 + k * (stripe + gap)
            out["paint"].append(PaintPolygon(ZEBRA, road.curve.strip(sa, sb, lo, lo + stripe)))
        out["crosswalks"].append(road.curve.strip(sa, sb, t0, t0 + n * stripe + (n - 1) * gap))
        ramp = cfg.roadside.curb_cut_ramp
        out["curb_cuts"].append(road.curve.strip(sa, sb, -hr - curb_w - ramp, -hr + 0.02))
        out["curb_cuts"].append(road.curve.strip(sa, sb, hl - 0.02, hl + curb_w + ramp))
        d = b
    width = _u(rng, mk.stop_line_width)
    if rng.random() < mk.stop_line_prob:
        # across the incoming lanes only: right of the centreline at the end node, left at the start node
        inner = style.centre_gap / 2 + style.paint_width + 0.05
        lo, hi = (-road.lanes * road.lane_width, -inner) if end == 1 else (inner, road.lanes * road.lane_width)
        sa, sb = sorted((to_s(d + STOP_GAP), to_s(d + STOP_GAP + width)))
        out["paint"].append(PaintPolygon(STOP_LINE, road.curve.strip(sa, sb, lo, hi)))
    return d + STOP_GAP + width


def _dividers(road: Road, rng, cfg: WorldConfig, style: _Style, e0: float, e1: float, out: dict) -> None:
    mk = cfg.markings
    s0, s1 = e0, road.length - e1
    if s1 - s0 < 1.0:
        return
    yellow = bool(rng.random() < mk.yellow_centre_prob)
    if rng.random() < mk.double_centre_prob:
        off = (style.centre_gap + style.paint_width) / 2
        for t in (-off, off):
            out["paint"] += _line_paint(road, t, [(s0, s1)], SOLID, style, yellow)
    else:
        out["paint"] += _line_paint(road, 0.0, _dash_intervals(s0, s1, style.dash, style.gap), DASHED, style, yellow)
    out["dividers"].append(road.curve.offset(0.0, s0, s1))
    solid = bool(rng.random() < mk.solid_lane_line_prob)
    approach = _u(rng, mk.solid_approach_length) if rng.random() < mk.solid_approach_prob else 0.0
    for side in (-1, 1):  # -1: right side (traffic along the centreline), approaches nodes[1]
        for k in range(1, road.lanes):
            t = side * k * road.lane_width
            if solid:
                out["paint"] += _line_paint(road, t, [(s0, s1)], SOLID, style, False)
            else:
                a0 = approach if side == 1 and _is_junction_end(road, 0) else 0.0
                a1 = approach if side == -1 and _is_junction_end(road, 1) else 0.0
                a0, a1 = min(a0, (s1 - s0) / 3), min(a1, (s1 - s0) / 3)
                dashed = _dash_intervals(s0 + a0, s1 - a1, style.dash, style.gap)
                out["paint"] += _line_paint(road, t, dashed, DASHED, style, False)
                out["paint"] += _line_paint(road, t, [(s0, s0 + a0), (s1 - a1, s1)], SOLID, style, False)
            out["dividers"].append(road.curve.offset(t, s0, s1))


def _arrow_outline(kind: frozenset) -> Polygon:
    """Arrow in local (u forward, v left) metres, tail at u = 0, tip at u = ARROW_LENGTH."""
    shaft_w, head_w, head_l = 0.18, 0.7, 1.4
    straight = shapely.union_all(
        [
            shapely.box(0.0, -shaft_w, ARROW_LENGTH - head_l, shaft_w),
            Polygon([(ARROW_LENGTH - head_l, -head_w), (ARROW_LENGTH, 0.0), (ARROW_LENGTH - head_l, head_w)]),
        ]
    )
    parts = [shapely.box(0.0, -shaft_w, 2.6, shaft_w)] if "straight" not in kind else [straight]
    for side, sign in (("left", 1.0), ("right", -1.0)):
        if side in kind:
            bend = shapely.LineString([(2.2, 0.0), (3.2, sign * 0.55)]).buffer(shaft_w, cap_style="flat")
            head = Polygon([(3.0, sign * 0.35), (3.9, sign * 1.13), (3.7, sign * 0.16)])
            parts += [shapely.box(0.0, -shaft_w, 2.4, shaft_w), bend, head]
    return shapely.union_all(parts).simplify(0.01)


def _lane_turns(net: RoadNetwork) -> dict[tuple[int, int, int], frozenset]:
    turns = {}
    for lane in net.lanes:
        if lane.road >= 0:
            turns[(lane.road, lane.direction, lane.lane)] = frozenset(net.lanes[s].turn for s in lane.successors)
    return turns


def _approach_marks(road: Road, rng, cfg: WorldConfig, e: tuple[float, float], turns, out: dict) -> None:
    """Arrows and text in the lanes approaching each junction end."""
    mk = cfg.markings
    for end, direction in ((1, 1), (0, -1)):
        if not _is_junction_end(road, end):
            continue
        for k in range(road.lanes):
            kind = turns.get((road.index, direction, k), frozenset())
            t = road.lane_offset(direction, k)
            gap = e[end] + rng.uniform(3.0, 6.0)  # distance from this end to the arrow tip
            if gap + ARROW_LENGTH + 2.0 > road.length - e[1 - end] - 2.0:
                continue
            if kind and rng.random() < mk.arrow_prob:
                poly = _arrow_outline(kind)
                local = np.asarray(poly.exterior.coords)[:-1]
                # narrow lanes: squeeze the arrow sideways so it keeps clear of the lane lines and curb
                local[:, 1] *= min(1.0, (0.5 * road.lane_width - ARROW_CLEARANCE) / np.abs(local[:, 1]).max())
                tip_s = road.length - gap if end == 1 else gap
                s = tip_s - direction * (ARROW_LENGTH - local[:, 0])
                outline = road.curve.to_world(s, t + direction * local[:, 1])
                out["paint"].append(PaintPolygon(ARROWS.get(kind, ARROW_OTHER), outline))
            text_gap = gap + ARROW_LENGTH + rng.uniform(2.0, 4.0)
            if rng.random() < mk.text_prob and text_gap + TEXT_LENGTH < road.length - e[1 - end] - 2.0:
                s_mid = road.length - text_gap - TEXT_LENGTH / 2 if end == 1 else text_gap + TEXT_LENGTH / 2
                centre = road.curve.to_world(np.array(s_mid), np.array(t))
                heading = float(road.curve.heading(np.array(s_mid))) + (0.0 if direction == 1 else np.pi)
                text = str(mk.texts[int(rng.integers(len(mk.texts)))])
                out["texts"].append(TextMark(text, centre, heading, TEXT_LENGTH, road.lane_width - 0.8))


def _manholes(road: Road, rng, cfg: WorldConfig, e: tuple[float, float], out: dict) -> None:
    s0, s1 = e[0], road.length - e[1]
    if s1 - s0 < 4.0:
        return
    for _ in range(int(rng.poisson(cfg.markings.manholes_per_100m * (s1 - s0) / 100.0))):
        direction = int(rng.choice([-1, 1]))
        k = int(rng.integers(road.lanes))
        t = road.lane_offset(direction, k) + rng.uniform(-0.6, 0.6)
        c = road.curve.to_world(np.array(rng.uniform(s0 + 1.0, s1 - 1.0)), np.array(t))
        disc = shapely.Point(c).buffer(float(rng.uniform(0.3, 0.4)), quad_segs=8)
        out["manholes"].append(disc)


def layout_markings(cfg: WorldConfig, net: RoadNetwork, rng: np.random.Generator) -> Markings:
    """All paint of a location and the GT dividers and crosswalks it defines."""
    mk = cfg.markings
    style = _Style(_u(rng, mk.paint_width), _u(rng, mk.dash_length), _u(rng, mk.gap_length), mk.centre_gap)
    out: dict = {"paint": [], "texts": [], "dividers": [], "crosswalks": [], "curb_cuts": [], "manholes": []}
    turns = _lane_turns(net)
    approach = np.zeros((len(net.roads), 2))
    for road in net.roads:
        e = (_arm_end(road, rng, cfg, style, 0, out), _arm_end(road, rng, cfg, style, 1, out))
        approach[road.index] = e
        _dividers(road, rng, cfg, style, e[0], e[1], out)
        _approach_marks(road, rng, cfg, e, turns, out)
        _manholes(road, rng, cfg, e, out)
    # manholes stay clear of paint: a manhole cover is never painted over
    painted = shapely.union_all([Polygon(p.outline) for p in out["paint"]]).buffer(0.3)
    shapely.prepare(painted)
    for disc in out["manholes"]:
        if not painted.intersects(disc):
            out["paint"].append(PaintPolygon(MANHOLE, np.asarray(disc.exterior.coords)[:-1]))
    return Markings(
        tuple(out["paint"]), tuple(out["texts"]), tuple(out["dividers"]), tuple(out["crosswalks"]),
        tuple(out["curb_cuts"]), approach,
    )
