"""GT map as human annotators draw HD maps (world.annotation), not as the paint lies.

Off (the default), the GT is exact (mapping.data.synthetic.gt.world_map): dividers cover
their painted extent, a crossing is the outline of its stripes, boundaries are the
carriageway's edge. Real HD maps follow conventions that differ from the paint, which is
part of why the paper's pseudo-labels score low against them:

- boundaries at the curb line: the carriageway's outline grown by boundary_offset_m
  (0.25 m = the curb band, where the curb face rises);
- dividers continue past their painted ends by a length drawn per end
  (divider_extension_m), straight along their end direction, inside the carriageway;
- a crossing is the annotator's box: the minimum rotated rectangle of its stripes, grown
  along the road by a margin drawn per side (crossing_margin_m) and across the road to the
  curbs (cut by the carriageway, then boxed again);
- every element is clicked: vertices every vertex_spacing_m along it (its ends, a polygon's
  corners kept), each displaced by N(0, vertex_noise_m^2) per axis, straight lines between.

World frame, metres. Draws come from the location's own "annotation" stream, so the
conventions change no other part of the world.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from shapely.geometry.polygon import orient

from mapping.conventions import MapClass
from mapping.data.records import MapElement, VectorMap
from mapping.data.synthetic.config import AnnotationConfig
from mapping.data.synthetic.gt import _lines, clip_polygon, clip_polyline


def _clicks(points: np.ndarray, spacing: float, noise: float, rng: np.random.Generator) -> np.ndarray:
    """A polyline redrawn through vertices about `spacing` apart (ends kept), each with click noise."""
    line = LineString(points)
    n = max(int(np.ceil(line.length / spacing)), 1)
    pts = np.asarray([line.interpolate(d).coords[0] for d in np.linspace(0.0, line.length, n + 1)])[:, :2]
    return pts + rng.normal(0.0, noise, size=pts.shape)


def _extend(points: np.ndarray, before: float, after: float) -> np.ndarray:
    """The polyline continued straight along its end directions by `before` / `after` metres."""
    p = np.asarray(points, dtype=np.float64)
    d0, d1 = p[0] - p[1], p[-1] - p[-2]
    d0, d1 = d0 / max(np.linalg.norm(d0), 1e-9), d1 / max(np.linalg.norm(d1), 1e-9)
    return np.concatenate([[p[0] + before * d0], p, [p[-1] + after * d1]])


def _box(geom) -> np.ndarray:
    """(4, 2) corners of the minimum rotated rectangle, counter-clockwise, not closed."""
    return np.asarray(orient(geom.minimum_rotated_rectangle, 1.0).exterior.coords)[:4]


def _crossing(outline: np.ndarray, surface, c: AnnotationConfig, rng: np.random.Generator) -> np.ndarray:
    """The annotator's box of one crossing: grown along the road by a margin per side, across to the curbs."""
    box = _box(Polygon(outline))
    e0, e1 = box[1] - box[0], box[2] - box[1]
    along, across = (e0, e1) if np.linalg.norm(e0) < np.linalg.norm(e1) else (e1, e0)  # stripes span the road
    ua, uc = along / np.linalg.norm(along), across / np.linalg.norm(across)
    centre = box.mean(0)
    half_a, half_c = np.linalg.norm(along) / 2, np.linalg.norm(across) / 2 + 3.0  # 3 m past the curbs, then cut
    m0, m1 = rng.uniform(*c.crossing_margin_m, size=2)
    corners = [centre + sa * ua + sc * uc for sa, sc in
               ((-(half_a + m0), -half_c), (half_a + m1, -half_c), (half_a + m1, half_c), (-(half_a + m0), half_c))]
    cut = shapely.make_valid(Polygon(corners)).intersection(surface)
    parts = [g for g in getattr(cut, "geoms", [cut]) if g.geom_type == "Polygon" and not g.is_empty]
    if not parts:
        return box
    keep = max(parts, key=lambda g: g.intersection(Polygon(outline)).area)
    return _box(keep)


def annotated_map(dividers, crosswalks, surface, area: tuple[float, float, float, float], c: AnnotationConfig,
                  rng: np.random.Generator) -> VectorMap:
    """The world GT as annotated (module docstring), clipped to the area."""
    box = shapely.box(*area)
    inside = surface.buffer(c.boundary_offset_m, join_style="round") if c.boundary_offset_m else surface
    elements = []
    for d in dividers:
        ext = _extend(d, *rng.uniform(*c.divider_extension_m, size=2))
        for piece in _lines(LineString(ext).intersection(surface)):
            drawn = _clicks(piece, c.vertex_spacing_m, c.vertex_noise_m, rng)
            elements += [MapElement(int(MapClass.DIVIDER), p) for p in clip_polyline(drawn, box)]
    for outline in crosswalks:
        corners = _crossing(np.asarray(outline), surface, c, rng) + rng.normal(0.0, c.vertex_noise_m, size=(4, 2))
        elements += [MapElement(int(MapClass.PED_CROSSING), p) for p in clip_polygon(corners, box)]
    for geom in getattr(inside, "geoms", [inside]):
        for ring in [geom.exterior, *geom.interiors]:
            drawn = _clicks(np.asarray(ring.coords), c.vertex_spacing_m, c.vertex_noise_m, rng)
            drawn[-1] = drawn[0]  # a ring stays closed
            elements += [MapElement(int(MapClass.BOUNDARY), p) for p in _lines(LineString(drawn).intersection(box))]
    return VectorMap(tuple(elements))
