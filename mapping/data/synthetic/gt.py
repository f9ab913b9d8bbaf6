"""Ground truth of the synthetic world: the world-frame vector map, and GT in an ego frame.

The BEV ego frame is the gravity-aligned ("planar") ego frame: the ego pose's xy
translation and its yaw (the heading of its x axis projected on the ground), as
nuScenes/MapTR GT extraction does; pitch and roll (well under a degree here) are
ignored for map GT and BEV rasters. Clipping to a box splits polylines where they
leave and re-enter it; polygons come out closed (first == last) and counter-clockwise.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from shapely.geometry.polygon import orient

from mapping.conventions import BEV, BevGrid, MapClass
from mapping.data.records import MapElement, VectorMap
from mapping.semantics.taxonomy import FINE_TO_ROAD_LUT

MIN_PIECE = 1e-3  # m: clipped pieces shorter than this (touching the box) are dropped


def planar_pose(ego_to_world: np.ndarray) -> np.ndarray:
    """(3, 3) planar world_from_ego: rotation by the yaw of the ego x axis, xy translation."""
    t = np.asarray(ego_to_world, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"ego_to_world must be a (4, 4) pose, got {t.shape}")
    yaw = np.arctan2(t[1, 0], t[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, t[0, 3]], [s, c, t[1, 3]], [0.0, 0.0, 1.0]])


def _lines(geom) -> list[np.ndarray]:
    if geom.is_empty:
        return []
    if geom.geom_type in ("MultiLineString", "GeometryCollection"):
        merged = shapely.line_merge(shapely.MultiLineString([g for g in geom.geoms if g.geom_type == "LineString"]))
        geoms = merged.geoms if hasattr(merged, "geoms") else [merged]
    elif geom.geom_type == "LineString":
        geoms = [geom]
    else:
        geoms = []
    return [np.asarray(g.coords)[:, :2] for g in geoms if g.length > MIN_PIECE]


def clip_polyline(points: np.ndarray, box: Polygon) -> list[np.ndarray]:
    """Pieces (N, 2) of a polyline inside box, in the polyline's direction."""
    return _lines(LineString(points).intersection(box))


def clip_polygon(points: np.ndarray, box: Polygon) -> list[np.ndarray]:
    """Closed counter-clockwise outlines (N, 2) of a polygon's parts inside box."""
    geom = shapely.make_valid(Polygon(points)).intersection(box)
    polys = [g for g in getattr(geom, "geoms", [geom]) if g.geom_type == "Polygon" and g.area > MIN_PIECE**2]
    return [np.asarray(orient(p, 1.0).exterior.coords)[:, :2] for p in polys]


def clip_map(vmap: VectorMap, box: Polygon) -> VectorMap:
    out = []
    for e in vmap.elements:
        pieces = clip_polygon(e.points, box) if e.is_polygon else clip_polyline(e.points, box)
        out.extend(MapElement(int(e.cls), p) for p in pieces)
    return VectorMap(tuple(out))


def world_map(dividers, crosswalks, surface, area: tuple[float, float, float, float]) -> VectorMap:
    """The world GT: dividers, crosswalk polygons and curb lines (the carriageway's rings), clipped to the area."""
    box = shapely.box(*area)
    elements = [MapElement(int(MapClass.DIVIDER), p) for d in dividers for p in clip_polyline(d, box)]
    elements += [MapElement(int(MapClass.PED_CROSSING), p) for c in crosswalks for p in clip_polygon(c, box)]
    for geom in getattr(surface, "geoms", [surface]):
        for ring in [geom.exterior, *geom.interiors]:
            elements += [MapElement(int(MapClass.BOUNDARY), p) for p in _lines(ring.intersection(box))]
    return VectorMap(tuple(elements))


def _bev_box(grid: BevGrid) -> Polygon:
    return shapely.box(grid.x_range[0], grid.y_range[0], grid.x_range[1], grid.y_range[1])


def gt_in_ego(location, ego_to_world: np.ndarray, grid: BevGrid = BEV) -> VectorMap:
    """The location's GT in the planar ego frame of ego_to_world, clipped to the grid's range."""
    world_from_ego = planar_pose(ego_to_world)
    ego_map = location.map_world.transformed(np.linalg.inv(world_from_ego))
    return clip_map(ego_map, _bev_box(grid))


def sample_labels(ground, xy: np.ndarray, outside: int = 255) -> np.ndarray:
    """Fine label ids (...) of the texels containing world xy (..., 2); `outside` off the raster."""
    xy = np.asarray(xy, dtype=np.float64)
    ix = np.floor((xy[..., 0] - ground.origin[0]) / ground.resolution).astype(np.int64)
    iy = np.floor((xy[..., 1] - ground.origin[1]) / ground.resolution).astype(np.int64)
    h, w = ground.label.shape
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    out = np.full(xy.shape[:-1], outside, np.uint8)
    out[inside] = ground.label[iy[inside], ix[inside]]
    return out


def world_bev_labels(location, ego_to_world: np.ndarray, grid: BevGrid) -> np.ndarray:
    """(H, W) uint8 true road classes at the grid's cell centres (nearest texel); off the world: MASK.

    Building footprints are in the label raster (id 27), so they come out as MASK too.
    """
    world_from_ego = planar_pose(ego_to_world)
    wxy = grid.cell_centres_xy() @ world_from_ego[:2, :2].T + world_from_ego[:2, 2]
    fine = sample_labels(location.ground, wxy, outside=255)  # 255 remaps to MASK (ids a model cannot produce)
    return FINE_TO_ROAD_LUT[fine]
