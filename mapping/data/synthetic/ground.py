"""Rasterise a location's ground: fine labels, albedo and the height grid (engine.sim.scene.GroundSurface).

Raster conventions are scene.py's: label[iy, ix] covers world x in [ox + ix r, ox + (ix+1) r)
and y likewise; heights sit on grid vertices origin + index * height_resolution.
Polygons are filled with cv2 at 1/8-texel precision (cv2 puts pixel centres at integer
coordinates, so world xy maps to (xy - origin) / r - 0.5).

Heights: a gentle plane plus long waves over the area; the carriageway has a crown
(camber rising from the curb line, capped); everything farther than the curb width
outside the carriageway is raised by the curb height (so the curb face falls on the
curb band, never on road texels) and the sidewalk rises slightly away from the curb;
curb cuts ramp down to road level; terrain gets smooth bumps.
"""

from __future__ import annotations

import cv2
import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon

from engine.sim.scene import GroundSurface
from mapping.data.synthetic.config import WorldConfig
from mapping.data.synthetic.markings import Markings, TextMark
from mapping.data.synthetic.roads import RoadNetwork
from mapping.data.synthetic.roadside import Roadside
from mapping.semantics.taxonomy import fine_id

ROAD, CURB, SIDEWALK = fine_id("construction--flat--road"), fine_id("construction--barrier--curb"), fine_id("sidewalk")
CURB_CUT, DRIVEWAY, TERRAIN = fine_id("curb-cut"), fine_id("driveway"), fine_id("terrain")
BUILDING = fine_id("construction--structure--building")
SHIFT = 3  # cv2 fixed-point bits


def _rings(geom) -> list[np.ndarray]:
    if geom.is_empty:
        return []
    polys = geom.geoms if isinstance(geom, (MultiPolygon, shapely.GeometryCollection)) else [geom]
    out = []
    for p in polys:
        if isinstance(p, Polygon) and not p.is_empty:
            out.append(np.asarray(p.exterior.coords))
            out.extend(np.asarray(h.coords) for h in p.interiors)
    return out


class _Canvas:
    """World polygons -> cv2 fixed-point contours for one raster (texel or vertex convention)."""

    def __init__(self, origin: np.ndarray, resolution: float, centre_offset: float) -> None:
        self.origin, self.res, self.off = origin, resolution, centre_offset

    def contour(self, xy: np.ndarray) -> np.ndarray:
        uv = (np.asarray(xy, dtype=np.float64) - self.origin) / self.res - self.off
        return np.round(uv * (1 << SHIFT)).astype(np.int32).reshape(-1, 1, 2)

    def fill(self, img: np.ndarray, geoms, value) -> None:
        """Fill shapely polygons / (K, 2) outlines; holes of a polygon stay unfilled (even-odd over its rings)."""
        for g in geoms:
            rings = [np.asarray(g)] if isinstance(g, np.ndarray) else _rings(g)
            if rings:
                cv2.fillPoly(img, [self.contour(r) for r in rings], value, lineType=cv2.LINE_8, shift=SHIFT)


def _noise(shape: tuple[int, int], cell_px: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth value noise, ~unit std, with features about cell_px texels wide."""
    h, w = shape
    gh, gw = max(int(h / cell_px) + 2, 3), max(int(w / cell_px) + 2, 3)
    small = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _text_patch(mark: TextMark, res: float) -> np.ndarray:
    """(rows along the lane, cols across) mask; row 0 is the far (forward) end, col 0 the driver's left."""
    font, thick = cv2.FONT_HERSHEY_SIMPLEX, 3
    (tw, th), base = cv2.getTextSize(mark.text, font, 2.0, thick)
    glyph = np.zeros((th + base + 8, tw + 8), np.uint8)
    cv2.putText(glyph, mark.text, (4, th + 4), font, 2.0, 255, thick, cv2.LINE_AA)
    rows, cols = max(int(mark.length / res), 2), max(int(mark.width / res), 2)
    return cv2.resize(glyph, (cols, rows), interpolation=cv2.INTER_AREA) > 96


def _draw_text(label: np.ndarray, paint_mask: np.ndarray, mark: TextMark, origin: np.ndarray, res: float, value: int) -> None:
    patch = _text_patch(mark, res).astype(np.uint8)
    rows, cols = patch.shape
    h = np.array([np.cos(mark.heading), np.sin(mark.heading)])
    right = np.array([h[1], -h[0]])
    # world texel centre p -> patch coords: col = (p - c).right / res + cols/2 - 0.5, row = -(p - c).h / res + rows/2 - 0.5
    half = 0.5 * np.hypot(mark.length, mark.width) + res
    lo = np.floor((mark.centre - half - origin) / res).astype(int)
    hi = np.ceil((mark.centre + half - origin) / res).astype(int)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [label.shape[1], label.shape[0]])
    if np.any(hi <= lo):
        return
    p0 = origin + (lo + 0.5) * res - mark.centre  # world offset of window pixel (0, 0)
    m = np.array(
        [[right[0], right[1], p0 @ right / res + cols / 2 - 0.5], [-h[0], -h[1], -(p0 @ h) / res + rows / 2 - 0.5]]
    )
    win = cv2.warpAffine(patch, m, (int(hi[0] - lo[0]), int(hi[1] - lo[1])),
                         flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0)  # fmt: skip
    sl = (slice(lo[1], hi[1]), slice(lo[0], hi[0]))
    label[sl][win > 0] = value
    paint_mask[sl][win > 0] = 1


def rasterise_labels(cfg, net: RoadNetwork, marks: Markings, side: Roadside, origin, shape) -> tuple[np.ndarray, ...]:
    """(label, paint colour code 0 none / 1 white / 2 yellow) rasters."""
    res = cfg.locations.label_resolution
    cv = _Canvas(origin, res, 0.5)
    label = np.full(shape, TERRAIN, np.uint8)
    surf = net.surface
    curb_zone = surf.buffer(side.curb_width, quad_segs=8)
    cv.fill(label, [surf.buffer(side.curb_width + side.sidewalk_width, quad_segs=8)], SIDEWALK)
    cv.fill(label, [curb_zone], CURB)
    band = curb_zone.difference(surf)
    beyond = [Polygon(d).difference(curb_zone) for d in side.driveways]
    cv.fill(label, beyond, DRIVEWAY)
    cv.fill(label, [Polygon(c).intersection(band) for c in side.curb_cuts], CURB_CUT)
    cv.fill(label, [surf], ROAD)
    colour = np.zeros(shape, np.uint8)
    for p in marks.paint:
        cv.fill(label, [p.outline], p.label)
        cv.fill(colour, [p.outline], 2 if p.yellow else 1)
    for t in marks.texts:
        _draw_text(label, colour, t, origin, res, fine_id("marking--discrete--text"))
    for tree in side.trees:
        if tree.in_sidewalk:
            cv.fill(label, [shapely.Point(tree.position).buffer(0.6, cap_style="square")], TERRAIN)
    cv.fill(label, [b.footprint for b in side.buildings], BUILDING)
    unpainted = np.zeros(256, bool)
    unpainted[[ROAD, fine_id("object--manhole")]] = True
    colour[unpainted[label]] = 0  # manholes (and road showing through) stay unpainted
    return label, colour


_BASE_RGB = {
    ROAD: (88, 88, 90), CURB: (172, 171, 166), SIDEWALK: (152, 149, 142), CURB_CUT: (160, 158, 150),
    DRIVEWAY: (118, 116, 112), TERRAIN: (72, 94, 44), BUILDING: (90, 90, 90), fine_id("object--manhole"): (52, 52, 55),
}  # fmt: skip


def shade_albedo(cfg, label: np.ndarray, colour: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Albedo (H, W, 3) uint8: per-class base colour with texture noise; paint worn by noise patches.

    Works channel by channel on contiguous planes: interleaved (H, W, 3) float math is
    several times slower in numpy, and this runs on every location build.
    """
    res = cfg.locations.label_resolution
    lut = np.zeros((256, 3), np.float32)
    for k, rgb in _BASE_RGB.items():
        lut[k] = rgb
    tone = rng.uniform(0.85, 1.15, size=3).astype(np.float32)  # per-location asphalt / concrete / grass tone
    lut[ROAD] *= tone[0]
    lut[[SIDEWALK, CURB, CURB_CUT]] *= tone[1]
    lut[TERRAIN] *= tone[2]
    lo = _noise(label.shape, 3.0 / res, rng)
    mid = _noise(label.shape, 0.6 / res, rng)
    grain = rng.standard_normal(label.shape, dtype=np.float32)
    grain *= 6.0
    terrain = (label == TERRAIN).astype(np.float32)
    shade = 1.0 + (0.08 + 0.12 * terrain) * lo + 0.05 * mid  # grass is patchier
    dirt = np.clip(lo - 1.0, 0.0, 1.0) * terrain * 0.6  # brown patches in the grass
    keep = 1.0 - dirt
    wear = float(rng.uniform(*cfg.markings.wear))
    painted = colour > 0
    worn = wear * np.clip(0.5 + 0.5 * _noise(label.shape, 0.4 / res, rng)[painted], 0.0, 1.0)
    paint_rgb = np.array([[0, 0, 0], [228, 228, 222], [222, 178, 52]], np.float32)[colour[painted]]
    shade_p = shade[painted]
    out = np.empty((*label.shape, 3), np.uint8)
    for c, brown in enumerate((112.0, 96.0, 72.0)):
        ch = cv2.LUT(label, np.ascontiguousarray(lut[:, c]))
        ch *= shade
        ch += grain
        ch *= keep
        ch += dirt * brown
        asphalt = lut[ROAD, c] * shade_p
        ch[painted] = (1.0 - worn) * paint_rgb[:, c] + worn * asphalt + 0.8 * grain[painted]
        out[..., c] = np.clip(ch, 0, 255).astype(np.uint8)
    return out


def _vertex_grid(origin: np.ndarray, hres: float, shape_v: tuple[int, int]) -> np.ndarray:
    iy, ix = np.meshgrid(np.arange(shape_v[0]), np.arange(shape_v[1]), indexing="ij")
    return np.stack([origin[0] + ix * hres, origin[1] + iy * hres], -1)


def build_heights(cfg, net: RoadNetwork, side: Roadside, label: np.ndarray, origin, rng) -> np.ndarray:
    """(Hh, Wh) float32 ground z at the height-grid vertices."""
    el, res, hres = cfg.elevation, cfg.locations.label_resolution, cfg.locations.height_resolution
    f = int(round(hres / res))
    shape_v = (label.shape[0] // f + 1, label.shape[1] // f + 1)
    xy = _vertex_grid(origin, hres, shape_v)
    phi = rng.uniform(0, 2 * np.pi)
    z = rng.uniform(*el.slope) / 100.0 * (xy[..., 0] * np.cos(phi) + xy[..., 1] * np.sin(phi))
    for _ in range(2):
        psi, lam = rng.uniform(0, 2 * np.pi), rng.uniform(*el.undulation_wavelength)
        amp = 0.5 * rng.uniform(*el.undulation)
        z += amp * np.sin(2 * np.pi * (xy[..., 0] * np.cos(psi) + xy[..., 1] * np.sin(psi)) / lam + rng.uniform(0, 2 * np.pi))
    # signed distance to the curb line at texel resolution, sampled at the vertices
    road = np.zeros(label.shape, np.uint8)
    _Canvas(origin, res, 0.5).fill(road, [net.surface], 1)
    d_in = cv2.distanceTransform(road, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * res
    d_out = cv2.distanceTransform(1 - road, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * res
    iy = np.minimum(np.arange(shape_v[0]) * f, label.shape[0] - 1)
    ix = np.minimum(np.arange(shape_v[1]) * f, label.shape[1] - 1)
    d_in, d_out, lab_v = d_in[np.ix_(iy, ix)], d_out[np.ix_(iy, ix)], label[np.ix_(iy, ix)]
    z += el.camber / 100.0 * np.minimum(d_in, el.camber_cap)
    lift = np.where(d_out >= side.curb_width, side.curb_height, 0.0)
    lift += el.sidewalk_cross_slope / 100.0 * np.clip(d_out - side.curb_width, 0.0, side.sidewalk_width)
    cut = np.zeros(shape_v, np.uint8)
    _Canvas(origin, hres, 0.0).fill(cut, [np.asarray(c) for c in side.curb_cuts], 1)
    ramp = np.clip(d_out / (side.curb_width + cfg.roadside.curb_cut_ramp), 0.0, 1.0)
    lift = np.where(cut > 0, ramp * lift, lift)
    outer = side.curb_width + side.sidewalk_width
    bumps = el.terrain_roughness * _noise(shape_v, 4.0 / hres, rng)
    fade = np.clip((d_out - outer) / 2.0, 0.0, 1.0) * (lab_v == TERRAIN)
    fade = cv2.GaussianBlur(fade.astype(np.float32), (0, 0), 1.0)
    return (z + lift + bumps * fade).astype(np.float32)


def build_ground(cfg: WorldConfig, net: RoadNetwork, marks: Markings, side: Roadside, rng) -> GroundSurface:
    res = cfg.locations.label_resolution
    origin = np.array(net.area[:2], dtype=np.float64)
    shape = (int(round((net.area[3] - net.area[1]) / res)), int(round((net.area[2] - net.area[0]) / res)))
    label, colour = rasterise_labels(cfg, net, marks, side, origin, shape)
    albedo = shade_albedo(cfg, label, colour, rng)
    height = build_heights(cfg, net, side, label, origin, rng)
    return GroundSurface(origin, res, label, albedo, cfg.locations.height_resolution, height)
