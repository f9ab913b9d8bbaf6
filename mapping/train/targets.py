"""BEV-side training targets of one sample, as numpy arrays (the dataset makes tensors of them).

- Map elements: each target element resampled by arc length to L points (polygons as
  closed rings, first == last) and normalised, (u, v) = normalize_points(x, y), the
  model's point coordinates. Elements are kept in their VectorMap order.
- BEV segmentation: per map class, the target elements drawn as lines of a given width
  on the model BEV grid (rows along -x, columns along -y, mapping.conventions), polygons
  as their closed outline (MapTRv2 rasterises every class as lines).
- BEV mask: the pseudo-label's observed mask (on pseudo_label_grid) resampled to another
  BEV raster over the same range: a cell is observed when at least half of its area is.
"""

from __future__ import annotations

import cv2
import numpy as np

from mapping.conventions import MAP_CLASS_NAMES, NUM_POINTS, POLYGON_CLASSES, BevGrid, normalize_points
from mapping.data.records import VectorMap
from mapping.geometry import resample_polyline

NUM_CLASSES = len(MAP_CLASS_NAMES)


def element_targets(vmap: VectorMap, num_points: int = NUM_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """(G,) int64 classes and (G, L, 2) float32 normalised points of a sample's target elements."""
    classes = np.array([int(e.cls) for e in vmap.elements], dtype=np.int64)
    if not len(classes):
        return classes, np.zeros((0, num_points, 2), np.float32)
    pts = [resample_polyline(e.points, num_points, closed=int(e.cls) in POLYGON_CLASSES) for e in vmap.elements]
    return classes, normalize_points(np.stack(pts)).astype(np.float32)


def rasterize_bev_seg(vmap: VectorMap, grid: BevGrid, width_m: float) -> np.ndarray:
    """(C, H, W) float32 0/1 per-class line rasters of the elements on `grid`."""
    out = np.zeros((NUM_CLASSES, *grid.shape), np.uint8)
    thickness = max(1, int(round(width_m / grid.resolution)))
    shift = 4  # cv2 fixed-point sub-pixel bits: 1/16 px vertex precision
    for e in vmap.elements:
        rc = grid.xy_to_pixel(e.points)
        # cv2 points are (x = col, y = row) with pixel centres at integers: subtract 0.5
        xy = np.round((rc[:, ::-1] - 0.5) * (1 << shift)).astype(np.int32)
        closed = int(e.cls) in POLYGON_CLASSES
        cv2.polylines(out[int(e.cls)], [xy], closed, 1, thickness=thickness, lineType=cv2.LINE_8, shift=shift)
    return out.astype(np.float32)


def resample_mask(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool observed mask -> (h, w) bool over the same BEV range (area fraction >= 0.5)."""
    if mask.ndim != 2 or mask.dtype != bool:
        raise ValueError(f"mask must be an (H, W) bool array, got {mask.shape} {mask.dtype}")
    if tuple(mask.shape) == tuple(shape):
        return mask.copy()
    frac = cv2.resize(mask.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    return frac >= 0.5
