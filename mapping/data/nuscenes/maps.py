"""GT vector map elements from a nuScenes map expansion, as MapTR's nuScenes converter makes them.

A frame is given by its planar pose world_from_frame (3x3: xy translation and a yaw)
and a BevGrid over its axes. MapTR's rules (tools/maptrv2/custom_nusc_map_converter.py,
VectorizedLocalMap) for the patch = the grid's box placed by the pose:

- divider: every road_divider and lane_divider line cut by the patch; each piece is one
  element (no merging across records).
- ped_crossing: valid ped_crossing polygons cut by the patch, unioned; every exterior
  and interior ring of the union is one closed polygon. Here rings are counter-clockwise
  (the project's convention; MapTR's info files hold exteriors clockwise, see
  mapping.labels.export_maptr).
- boundary: valid road_segment and lane polygons cut by the patch, unioned; every ring of
  the union, intersected with the box shrunk by 0.2 m (which drops the cut along the
  patch edge) and line-merged, gives polylines; exteriors run clockwise, interiors
  counter-clockwise, as in MapTR.

Invalid polygons are skipped, as MapTR does. Coordinates: metres in the frame.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry import LineString, MultiLineString, Polygon
from shapely.geometry.polygon import orient

from mapping.conventions import BEV, BevGrid, MapClass
from mapping.data.records import MapElement, VectorMap

BOUNDARY_INSET_M = 0.2  # MapTR shrinks the patch by this before cutting boundary rings
MIN_LENGTH_M = 1e-6  # pieces shorter than this (touching the patch) are dropped


class MapGeometry:
    """World-frame shapely geometry of one map expansion, indexed by STR trees."""

    def __init__(self, name: str, dividers, crossings, roads):
        self.name = name
        self.dividers: tuple[LineString, ...] = tuple(dividers)  # road_divider + lane_divider lines
        self.crossings: tuple[Polygon, ...] = tuple(crossings)  # valid ped_crossing polygons
        self.roads: tuple[Polygon, ...] = tuple(roads)  # valid road_segment + lane polygons
        self._trees = {k: shapely.STRtree(list(getattr(self, k))) for k in ("dividers", "crossings", "roads")}

    @staticmethod
    def from_map_api(nusc_map) -> "MapGeometry":
        """From a nuscenes.map_expansion.map_api.NuScenesMap."""
        lines = [nusc_map.extract_line(r["line_token"]) for layer in ("road_divider", "lane_divider") for r in getattr(nusc_map, layer)]
        crossings = [nusc_map.extract_polygon(r["polygon_token"]) for r in nusc_map.ped_crossing]
        roads = [nusc_map.extract_polygon(r["polygon_token"]) for layer in ("road_segment", "lane") for r in getattr(nusc_map, layer)]
        return MapGeometry(
            nusc_map.map_name,
            tuple(ln for ln in lines if not ln.is_empty),
            tuple(p for p in crossings if p.is_valid and not p.is_empty),
            tuple(p for p in roads if p.is_valid and not p.is_empty),
        )

    def _near(self, attr: str, patch: Polygon) -> list:
        items = getattr(self, attr)
        return [items[i] for i in sorted(self._trees[attr].query(patch))]

    def elements(self, world_from_frame: np.ndarray, grid: BevGrid = BEV) -> VectorMap:
        """GT elements inside grid's box of the frame placed at world_from_frame, in that frame."""
        wf = np.asarray(world_from_frame, dtype=np.float64)
        if wf.shape != (3, 3):
            raise ValueError(f"world_from_frame must be a (3, 3) planar pose, got {wf.shape}")
        fw = np.linalg.inv(wf)
        to_frame = [fw[0, 0], fw[0, 1], fw[1, 0], fw[1, 1], fw[0, 2], fw[1, 2]]
        box = shapely.box(grid.x_range[0], grid.y_range[0], grid.x_range[1], grid.y_range[1])
        patch = affinity.affine_transform(box, [wf[0, 0], wf[0, 1], wf[1, 0], wf[1, 1], wf[0, 2], wf[1, 2]])

        def cut(geoms):
            # into the frame first, then cut by the exact box: cuts land exactly on the range border
            out = []
            for g in geoms:
                piece = affinity.affine_transform(g, to_frame).intersection(box)
                if not piece.is_empty:
                    out.append(piece)
            return out

        elements = [MapElement(int(MapClass.DIVIDER), p) for g in cut(self._near("dividers", patch)) for p in _line_parts(g)]
        for poly in _polygons(shapely.unary_union(cut(self._near("crossings", patch)))):
            for ring in (poly.exterior, *poly.interiors):
                pts = np.asarray(orient(Polygon(ring), 1.0).exterior.coords)[:, :2]
                if len(pts) >= 4:
                    elements.append(MapElement(int(MapClass.PED_CROSSING), pts))
        inner = box.buffer(-BOUNDARY_INSET_M, join_style="mitre")
        for poly in _polygons(shapely.unary_union(cut(self._near("roads", patch)))):
            rings = [(poly.exterior, False), *((r, True) for r in poly.interiors)]
            for ring, want_ccw in rings:
                coords = np.asarray(ring.coords)
                line = LineString(coords if bool(shapely.is_ccw(ring)) == want_ccw else coords[::-1])
                elements += [MapElement(int(MapClass.BOUNDARY), p) for p in _line_parts(_merge(line.intersection(inner)))]
        return VectorMap(tuple(elements))


def _polygons(geom) -> list[Polygon]:
    return [g for g in shapely.get_parts(geom) if isinstance(g, Polygon) and not g.is_empty]


def _merge(geom):
    return shapely.line_merge(geom) if isinstance(geom, MultiLineString) else geom


def _line_parts(geom) -> list[np.ndarray]:
    """(N, 2) arrays of the line pieces in geom (points and polygon pieces ignored)."""
    out = []
    for g in shapely.get_parts(geom):
        if isinstance(g, LineString) and g.length > MIN_LENGTH_M:
            out.append(np.asarray(g.coords, dtype=np.float64)[:, :2])
    return out
