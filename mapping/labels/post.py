"""Post-processing and vectorisation of a BEV class map into a pseudo-label (Hydra group `post`).

Input: an (H, W) uint8 map of mapping.conventions.RoadClass over the padded BEV grid
(grid.padded(pad_px); rows along -x, columns along -y, pixel centres at k + 0.5) and
optionally the observed mask of the render. Output: a PseudoLabel with the map
elements in ego metres (x forward, y left) clipped to the unpadded BEV range, the
post-processed observed mask over the unpadded grid and its coverage.

Steps (paper, Supp. A; parameters of the reference implementation, REFERENCE.md):
 1. enclosed small components take the enclosing class
 2. over-thick lane components become road (+ symbol rule for arrows: extension)
 3. small components touching the mask become mask (lane markings spared: extension)
 4. outside+mask smoothed (open, close, erode); 1 and 3 repeated
 5. crosswalks closed (joins zebra stripes: extension), small ones dropped,
    Suzuki-Abe outer borders (cv2.findContours) -> iterative RDP
 6. lanes dilated, thinned (Zhang-Suen) -> longest skeleton paths (two BFS, branches
    become new lines) -> dashes joined across observed road (extension) -> short lines
    dropped (the reference drops short skeleton pieces before tracing) -> iterative RDP
 7. boundary = outside pixels on the 3x3 morphological gradient of the road surface
    (road, and by extension markings and crosswalks), thinned -> paths -> RDP
 8. dividers lying for >= 80 % of their length within 0.85 m of the boundaries or
    crosswalk areas (their union) dropped
 9. everything clipped to the unpadded range (crosswalk slivers dropped), simplified
    again where clipping added points, converted to metres (BevGrid.pixel_to_xy of the
    padded grid)
Every pixel threshold is given at 20 px/m and scaled to the raster's resolution by
PostConfig.in_pixels (lengths linearly, areas quadratically): the reference states
them in pixels at 20 px/m only, and they describe metric sizes (a 2 m wide blob is no
line marking at any resolution). The observed mask is "rendered and not of the mask
class" after steps 1-4, which may turn mask pixels into road (step 1) and back.
"""

from __future__ import annotations

import dataclasses
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np
import shapely
from shapely.geometry.polygon import orient

from mapping.conventions import (
    BEV,
    NUM_POINTS,
    NUM_ROAD_CLASSES,
    PSEUDO_LABEL_PAD_PX,
    PSEUDO_LABEL_RESOLUTION,
    BevGrid,
    MapClass,
)
from mapping.data.records import MapElement, VectorMap
from mapping.labels import morphology as morph
from mapping.labels import vectorize as vec

_LENGTH = {"scale": "length"}
_AREA = {"scale": "area"}


@dataclass(frozen=True)
class PostConfig:
    """Post-processing parameters; `*_px` are pixels at reference_px_per_m (20 px/m).

    Defaults are the reference implementation's values, except the five extensions
    (symbol_*, mask_touch_spares_lanes, crosswalk_close_px, boundary_includes_markings,
    join_*) and two values (lane_min_skeleton_px, crosswalk_clip_min_area_px), which
    conf/post/reference.yaml sets back. Each departure is there for a failure of the
    reference on the synthetic world's true BEV (mapping.labels.oracle).
    """

    # 1. enclosed components up to this area take the enclosing class
    enclosed_outside_max_area_px: float = field(default=2e4, metadata=_AREA)
    enclosed_crosswalk_max_area_px: float = field(default=2e4, metadata=_AREA)
    enclosed_mask_max_area_px: float = field(default=5e4, metadata=_AREA)
    enclosed_road_max_area_px: float = field(default=2e4, metadata=_AREA)  # lane + crosswalk ignored
    # 2. lane components containing a disk this wide become road
    thick_lane_kernel_px: int = field(default=40, metadata=_LENGTH)
    # 2b. extension: short lane components much wider somewhere than their stroke (arrows)
    symbol_min_width_px: float = field(default=12.0, metadata=_LENGTH)  # 0.6 m
    symbol_width_ratio: float = 2.0  # <= 0 disables the rule
    symbol_max_length_px: float = field(default=200.0, metadata=_LENGTH)  # 10 m
    # 3. small components touching the mask become mask
    mask_touch_max_area_px: float = field(default=400.0, metadata=_AREA)
    mask_touch_max_distance_px: float = field(default=50.0, metadata=_LENGTH)
    # 3b. extension: not lane markings. Every dash is <= 400 px, so the rule removes each
    # dash the mask cuts, and a dashed line running into unobserved land loses its end.
    mask_touch_spares_lanes: bool = True
    # 4. outside + mask smoothing, then steps 1 (outside) and 3 again
    outside_open_px: int = field(default=10, metadata=_LENGTH)
    outside_close_px: int = field(default=20, metadata=_LENGTH)
    outside_erode_px: int = field(default=5, metadata=_LENGTH)
    repeat_enclosed_outside_max_area_px: float = field(default=2e4, metadata=_AREA)
    repeat_mask_touch_max_area_px: float = field(default=7e4, metadata=_AREA)
    # 6. lanes: dilated, thinned; lines of <= lane_min_skeleton_px skeleton pixels dropped.
    # The reference drops skeleton components of <= 50 px (2.5 m) before tracing, which
    # removes every dash of a 2-2.5 m dashed line before it can be joined, and a lone dash
    # (the only one of its line in range) in any case. Here the minimum applies to the
    # joined lines (with joining on), and is 1.5 m: shorter than any dash of the world.
    lane_dilate_px: int = field(default=15, metadata=_LENGTH)
    lane_min_skeleton_px: float = field(default=30.0, metadata=_LENGTH)  # reference: 50
    # 6b. extension: join dashes across gaps of observed road
    join_gap_px: float = field(default=200.0, metadata=_LENGTH)  # 10 m; 0 disables
    join_angle_deg: float = 15.0  # a lane change (3 m aside) needs > 16 deg even over 10 m
    join_tangent_px: float = field(default=40.0, metadata=_LENGTH)  # end direction fitted over 2 m
    join_min_piece_px: float = field(default=10.0, metadata=_LENGTH)  # shorter skeleton pieces never join
    # 5. crosswalks (close: extension joining zebra stripes; 0 disables)
    crosswalk_close_px: int = field(default=25, metadata=_LENGTH)
    crosswalk_min_area_px: float = field(default=400.0, metadata=_AREA)
    # 9. crosswalk parts clipped to <= this area are dropped: the GT, clipped alike, keeps
    # slivers of a crosswalk cut by the range edge (>= 0.1 m2 seen), and RDP outlines
    # overshoot the edge by thinner ones. Reference: 0 (keeps all)
    crosswalk_clip_min_area_px: float = field(default=20.0, metadata=_AREA)  # 0.05 m2
    # 7. boundary
    boundary_min_area_px: float = field(default=50.0, metadata=_LENGTH)  # a 1-2 px wide band: a length
    boundary_includes_markings: bool = True  # extension; the reference uses the road class alone
    # lines: branches, simplification
    min_branch_px: float = field(default=40.0, metadata=_LENGTH)
    max_points: int = NUM_POINTS
    rdp_eps_px: float = field(default=0.25, metadata=_LENGTH)
    rdp_step_px: float = field(default=0.25, metadata=_LENGTH)
    # 8. dividers within this distance of a boundary / crosswalk for >= this fraction are dropped
    near_dist_px: float = field(default=17.0, metadata=_LENGTH)  # 0.85 m
    near_fraction: float = 0.8
    reference_px_per_m: float = 20.0

    def __post_init__(self) -> None:
        if self.max_points < 4:
            raise ValueError(f"PostConfig.max_points must be >= 4 (a closed triangle), got {self.max_points}")
        if not (self.rdp_eps_px > 0 and self.rdp_step_px > 0):
            got = (self.rdp_eps_px, self.rdp_step_px)
            raise ValueError(f"PostConfig.rdp_eps_px and rdp_step_px must be > 0, got {got}")
        if not 0 < self.near_fraction <= 1:
            raise ValueError(f"PostConfig.near_fraction must be in (0, 1], got {self.near_fraction}")
        if self.reference_px_per_m <= 0:
            raise ValueError(f"PostConfig.reference_px_per_m must be > 0, got {self.reference_px_per_m}")

    def in_pixels(self, resolution: float) -> "PostConfig":
        """This config with every *_px field in pixels of a raster of `resolution` m/px."""
        s = 1.0 / (resolution * self.reference_px_per_m)
        changes = {}
        for f in dataclasses.fields(self):
            kind = f.metadata.get("scale")
            v = getattr(self, f.name)
            if kind == "length":
                changes[f.name] = max(1, round(v * s)) if isinstance(v, int) else v * s
            elif kind == "area":
                changes[f.name] = v * s * s
        return dataclasses.replace(self, **changes, reference_px_per_m=1.0 / resolution)


@dataclass(frozen=True)
class PseudoLabel:
    """The pseudo-label of one keyframe."""

    vectors: VectorMap  # ego frame, metres, clipped to the BEV range; <= max_points points each
    mask: np.ndarray  # (H, W) bool over the unpadded BEV grid: observed after post-processing
    coverage: float  # fraction of the BEV range observed (mask.mean())


@dataclass
class StepTimes:
    """Seconds per step of postprocess calls (for benchmarks): wall clock, and CPU time
    of the process (all threads; on a shared machine the steadier of the two)."""

    seconds: dict[str, float] = field(default_factory=dict)
    cpu_seconds: dict[str, float] = field(default_factory=dict)

    @contextmanager
    def step(self, name: str) -> Iterator[None]:
        t0, c0 = time.perf_counter(), time.process_time()
        yield
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0
        self.cpu_seconds[name] = self.cpu_seconds.get(name, 0.0) + time.process_time() - c0


def _check_inputs(class_map: np.ndarray, observed: np.ndarray | None, shape: tuple[int, int]) -> None:
    if not isinstance(class_map, np.ndarray) or class_map.dtype != np.uint8 or class_map.shape != shape:
        got = f"{getattr(class_map, 'shape', None)} {getattr(class_map, 'dtype', type(class_map).__name__)}"
        raise ValueError(f"class_map must be a uint8 array of the padded grid's shape {shape}, got {got}")
    if class_map.max(initial=0) >= NUM_ROAD_CLASSES:
        raise ValueError(f"class_map values must be RoadClass ids < {NUM_ROAD_CLASSES}, got max {class_map.max()}")
    bad = not isinstance(observed, np.ndarray) or observed.shape != shape or observed.dtype != bool
    if observed is not None and bad:
        got = f"{getattr(observed, 'shape', None)} {getattr(observed, 'dtype', type(observed).__name__)}"
        raise ValueError(f"observed must be a bool array of shape {shape}, got {got}")


def _clean(
    class_map: np.ndarray, observed: np.ndarray | None, p: PostConfig, t: StepTimes
) -> tuple[np.ndarray, np.ndarray]:
    """Steps 1-4 with a pixel-scaled config; returns the class map and the observed mask."""
    seg = class_map.copy()
    touching = tuple(c for c in morph.NOT_MASK if not (p.mask_touch_spares_lanes and c == morph.LANE))
    if observed is not None:
        seg[~observed] = morph.MASK
    with t.step("1 enclosed"):
        seg = morph.remove_enclosed(seg, morph.OUTSIDE, p.enclosed_outside_max_area_px)
        seg = morph.remove_enclosed(seg, morph.CROSSWALK, p.enclosed_crosswalk_max_area_px)
        seg = morph.remove_enclosed(seg, morph.MASK, p.enclosed_mask_max_area_px)
        seg = morph.remove_enclosed(seg, morph.ROAD, p.enclosed_road_max_area_px, ignore=(morph.LANE, morph.CROSSWALK))
    with t.step("2 thick lanes"):
        seg = morph.remove_thick_lanes(
            seg, p.thick_lane_kernel_px, p.symbol_min_width_px, p.symbol_width_ratio, p.symbol_max_length_px
        )
    with t.step("3 mask-touching"):
        seg = morph.remove_small_touching_mask(seg, p.mask_touch_max_area_px, p.mask_touch_max_distance_px, touching)
    rendered = np.ones(seg.shape, bool) if observed is None else observed
    with t.step("4 smooth outside"):
        seen = rendered & (seg != morph.MASK)
        seg = morph.smooth_outside(seg, seen, p.outside_open_px, p.outside_close_px, p.outside_erode_px)
        seg = morph.remove_enclosed(
            seg, morph.OUTSIDE, p.repeat_enclosed_outside_max_area_px, ignore=(morph.LANE, morph.CROSSWALK)
        )
        seg = morph.remove_small_touching_mask(
            seg, p.repeat_mask_touch_max_area_px, p.mask_touch_max_distance_px, touching
        )
    return seg, rendered & (seg != morph.MASK)


def clean_class_map(
    class_map: np.ndarray,
    observed: np.ndarray | None = None,
    cfg: PostConfig | None = None,
    grid: BevGrid | None = None,
    pad_px: int = PSEUDO_LABEL_PAD_PX,
) -> tuple[np.ndarray, np.ndarray]:
    """Steps 1-4 alone (for figures and inspection): the cleaned padded class map and
    the post-processed observed mask over the padded grid. Arguments as postprocess."""
    cfg = cfg or PostConfig()
    grid = grid or BEV.with_resolution(PSEUDO_LABEL_RESOLUTION)
    _check_inputs(class_map, observed, grid.padded(pad_px).shape)
    return _clean(class_map, observed, cfg.in_pixels(grid.resolution), StepTimes())


def _dividers(seg: np.ndarray, seen: np.ndarray, crosswalks: np.ndarray, p: PostConfig) -> list[np.ndarray]:
    """Step 6: divider polylines (pixels). With joining on, the reference's minimum
    skeleton size is applied to the joined lines, not to the single dashes: a dash
    shorter than that would be dropped before it could be joined."""
    joining = p.join_gap_px > 0
    min_piece = p.join_min_piece_px if joining else p.lane_min_skeleton_px
    lanes = morph.lane_skeleton(seg, p.lane_dilate_px, min_piece)
    # a first path shorter than min_branch_px (a short dash) waits for the joining
    dividers = vec.skeleton_paths(lanes, p.min_branch_px, min(min_piece, p.min_branch_px) if joining else None)
    if joining:
        # a dash gap is observed road or marking; the closed crosswalk (stripes and gaps) is not
        passable = seen & ((seg == morph.ROAD) | (seg == morph.LANE)) & ~crosswalks
        dividers = vec.join_collinear(dividers, passable, p.join_gap_px, p.join_angle_deg, p.join_tangent_px)
        dividers = [x for x in dividers if len(x) > p.lane_min_skeleton_px]  # skeleton pixels of its pieces
    return _simplified(dividers, p)


def _simplified(lines: list[np.ndarray], p: PostConfig, closed: bool = False) -> list[np.ndarray]:
    return [vec.simplify(x, p.max_points, p.rdp_eps_px, p.rdp_step_px, closed) for x in lines]


def _to_elements(cls: MapClass, parts: list[np.ndarray], grid: BevGrid) -> list[MapElement]:
    out = []
    for rc in parts:
        xy = grid.pixel_to_xy(rc)
        if cls == MapClass.PED_CROSSING:  # counter-clockwise in ego xy, closed
            xy = np.asarray(orient(shapely.Polygon(xy), 1.0).exterior.coords)
        out.append(MapElement(int(cls), xy))
    return out


def postprocess(
    class_map: np.ndarray,
    observed: np.ndarray | None = None,
    cfg: PostConfig | None = None,
    grid: BevGrid | None = None,
    pad_px: int = PSEUDO_LABEL_PAD_PX,
    times: StepTimes | None = None,
) -> PseudoLabel:
    """Pseudo-label of one keyframe from its padded BEV class map.

    grid is the unpadded BEV grid (default: the BEV range at 20 px/m); class_map and
    observed cover grid.padded(pad_px). observed=None means every pixel not of the
    mask class was observed. times, if given, receives the seconds of every step.
    """
    cfg = cfg or PostConfig()
    grid = grid or BEV.with_resolution(PSEUDO_LABEL_RESOLUTION)
    padded = grid.padded(pad_px)
    _check_inputs(class_map, observed, padded.shape)
    p = cfg.in_pixels(grid.resolution)
    t = times or StepTimes()
    seg, seen = _clean(class_map, observed, p, t)
    with t.step("5 crosswalks"):
        region = morph.crosswalk_region(seg, p.crosswalk_close_px, p.crosswalk_min_area_px)
        crossings = vec.region_polygons(region, p.max_points, p.rdp_eps_px, p.rdp_step_px, p.crosswalk_min_area_px)
    with t.step("6 dividers"):
        dividers = _dividers(seg, seen, region, p)
    with t.step("7 boundaries"):
        skel = morph.boundary_skeleton(seg, p.boundary_min_area_px, cfg.boundary_includes_markings)
        boundaries = _simplified(vec.skeleton_paths(skel, p.min_branch_px), p)
    with t.step("8 divider filter"):
        dividers = vec.drop_near(dividers, boundaries, crossings, p.near_dist_px, p.near_fraction)
    with t.step("9 clip"):
        box = (pad_px, pad_px, pad_px + grid.height, pad_px + grid.width)
        crossings = vec.clip_polygons(crossings, box, p.crosswalk_clip_min_area_px)
        elements = (
            _to_elements(MapClass.DIVIDER, _fit(vec.clip_lines(dividers, box), p), padded)
            + _to_elements(MapClass.PED_CROSSING, _fit(crossings, p, closed=True), padded)
            + _to_elements(MapClass.BOUNDARY, _fit(vec.clip_lines(boundaries, box), p), padded)
        )
        mask = seen[pad_px : pad_px + grid.height, pad_px : pad_px + grid.width].copy()
    return PseudoLabel(VectorMap(tuple(elements)), mask, float(mask.mean()))


def _fit(parts: list[np.ndarray], p: PostConfig, closed: bool = False) -> list[np.ndarray]:
    """Clipping adds points where an element leaves the range: simplify again where it overflows."""
    def fit(x: np.ndarray) -> np.ndarray:
        return x if len(x) <= p.max_points else vec.simplify(x, p.max_points, p.rdp_eps_px, p.rdp_step_px, closed)

    return [fit(x) for x in parts]
