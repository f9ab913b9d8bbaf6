"""Raster steps of the pseudo-label post-processing: clean a BEV class map, then
extract the lane, crosswalk and boundary rasters that vectorize.py turns into elements.

Inputs are (H, W) uint8 maps of mapping.conventions.RoadClass over the padded BEV
grid (rows along -x, columns along -y; nothing here depends on that). Every size is
in pixels of the raster given: callers scale the reference values with
PostConfig.in_pixels. Connectivity is 8 everywhere, as in the reference, and
"touching" means 8-adjacent. Each function returns a new array and never writes to
its inputs. Component-wise rules are evaluated for all components at once (label
image + bincount), not with one full-image mask per component as the reference does.
"""

from __future__ import annotations

import cv2
import numpy as np
from skimage.morphology import skeletonize

from mapping.conventions import RoadClass

MASK = int(RoadClass.MASK)
LANE = int(RoadClass.LANE_MARKING)
CROSSWALK = int(RoadClass.CROSSWALK)
ROAD = int(RoadClass.ROAD)
OUTSIDE = int(RoadClass.OUTSIDE)
BACKGROUND = int(RoadClass.BACKGROUND)

NOT_MASK = (LANE, CROSSWALK, ROAD, OUTSIDE, BACKGROUND)

_BOX3 = np.ones((3, 3), np.uint8)


def ellipse(size: int) -> np.ndarray:
    """Elliptic structuring element of an odd size >= 1.

    Even sizes are rounded up: OpenCV anchors an even kernel half a pixel off centre,
    so an open/close pair with it shifts the result by a pixel.
    """
    k = max(1, int(size)) | 1
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))


def components(mask: np.ndarray) -> tuple[int, np.ndarray]:
    """8-connected components of a binary mask: (count incl. background 0, int32 labels).

    Plain labelling: OpenCV's WithStats variant costs ~10x more on a 1 Mpx raster, so
    areas are counted only for the components that pass the cheaper tests first.
    """
    return cv2.connectedComponents(mask.view(np.uint8) if mask.dtype == bool else mask, connectivity=8)


def any_per_label(labels: np.ndarray, n: int, where: np.ndarray) -> np.ndarray:
    """(n,) bool: which labels have at least one pixel where `where` holds."""
    flags = np.zeros(n, bool)
    flags[labels[where]] = True
    return flags


def small_components(labels: np.ndarray, flagged: np.ndarray, max_area: float) -> np.ndarray | None:
    """Bool pixel mask of the flagged components whose area is <= max_area, or None
    when none is flagged. One pass over the label image (np.take, 4x faster than
    flagged[labels]); the counting and selecting then touch the flagged pixels only."""
    if not flagged.any():
        return None
    pix = np.take(flagged, labels)
    lab = labels[pix]
    pix[pix] = np.take(np.bincount(lab, minlength=len(flagged)) <= max_area, lab)
    return pix


def touches_border(labels: np.ndarray, n: int) -> np.ndarray:
    """(n,) bool: labels with a pixel on the raster's edge."""
    flags = np.zeros(n, bool)
    flags[np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])] = True
    return flags


def bbox(mask: np.ndarray, margin: int = 0) -> tuple[slice, slice] | None:
    """Slices of the bounding box of a mask grown by margin (clamped), None when empty."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if rows.size == 0:
        return None
    return (
        slice(max(rows[0] - margin, 0), rows[-1] + 1 + margin),
        slice(max(cols[0] - margin, 0), cols[-1] + 1 + margin),
    )


def _dilate3(mask: np.ndarray) -> np.ndarray:
    return cv2.dilate(mask.astype(np.uint8), _BOX3).astype(bool)


def remove_enclosed(seg: np.ndarray, enclosing: int, max_area: float, ignore: tuple[int, ...] = ()) -> np.ndarray:
    """Components of "neither `enclosing` nor `ignore`" that only border `enclosing`
    become `enclosing` (if their area <= max_area and they miss the image border).

    A neighbour of such a component that is not in it is either `enclosing` or an
    ignored class, so "only borders enclosing" == "touches no ignored pixel". An
    enclosed component lies strictly inside the bounding box of the enclosing class,
    so the work is done on that box; components reaching the box's edge are not enclosed.
    """
    out = seg.copy()
    box = bbox(seg == enclosing, margin=1)
    if box is None:
        return out
    crop = seg[box]
    free = crop != enclosing
    for c in ignore:
        free &= crop != c
    n, labels = components(free)
    keep = touches_border(labels, n)
    if ignore:
        keep |= any_per_label(labels, n, _dilate3(~free & (crop != enclosing)) & free)
    keep[0] = True
    pix = small_components(labels, ~keep, max_area)
    if pix is not None:
        out[box][pix] = enclosing
    return out


def remove_thick_lanes(
    seg: np.ndarray,
    kernel_px: int,
    symbol_min_width_px: float = 0.0,
    symbol_width_ratio: float = 0.0,
    symbol_max_length_px: float = 0.0,
) -> np.ndarray:
    """Lane-marking components that are too thick for a line marking become road.

    Reference rule: the component contains a disk of diameter kernel_px (its erosion by
    that ellipse is not empty), tested as max distance-to-background >= (k + 1) / 2.
    Symbol rule (off when symbol_width_ratio <= 0): a short component (bounding-box
    diagonal <= symbol_max_length_px) whose widest point (>= symbol_min_width_px) is
    >= symbol_width_ratio times its stroke width (median width along its skeleton):
    an arrow head on a thin shaft, which a line marking of constant width never is.
    Widths are 2 * distance - 1 (pixels across a strip).
    """
    out = seg.copy()
    box = bbox(seg == LANE, margin=1)
    if box is None:
        return out
    lane = seg[box] == LANE
    dist = cv2.distanceTransform(lane.view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5)
    r_thick = (ellipse(kernel_px).shape[0] + 1) / 2
    symbols = symbol_width_ratio > 0
    fat = dist >= (min(r_thick, (symbol_min_width_px + 1) / 2) if symbols else r_thick)
    if not fat.any():
        return out
    _, labels = components(lane)
    xy = cv2.findNonZero(fat.view(np.uint8)).reshape(-1, 2)
    lab, d = labels[xy[:, 1], xy[:, 0]], dist[xy[:, 1], xy[:, 0]]
    order = np.lexsort((-d, lab))  # per label, its widest pixel first
    firsts = order[np.r_[True, lab[order][1:] != lab[order][:-1]]]
    for k in firsts:
        i, (x, y), width = lab[k], xy[k], 2 * d[k] - 1
        drop = d[k] >= r_thick
        if not drop and symbols:
            stroke = _stroke_width(labels, dist, i, y, x, symbol_max_length_px)
            drop = stroke is not None and width >= symbol_width_ratio * max(stroke, 1.0)
        if drop:  # the 8-connected lane component through (x, y) becomes road
            cv2.floodFill(out, None, (int(x + box[1].start), int(y + box[0].start)), ROAD, 0, 0, 8)
    return out


def _stroke_width(labels: np.ndarray, dist: np.ndarray, i: int, r: int, c: int, max_length: float) -> float | None:
    """Median width along the skeleton of component i, if the component lies within
    max_length of its pixel (r, c) and its bounding box diagonal is <= max_length; else None."""
    L = int(np.ceil(max_length))
    win = (slice(max(r - L, 0), r + L + 1), slice(max(c - L, 0), c + L + 1))
    comp = labels[win] == i
    h, w = comp.shape
    at_edge = (comp[0].any() and win[0].start > 0) or (comp[-1].any() and win[0].stop < labels.shape[0])
    at_edge |= (comp[:, 0].any() and win[1].start > 0) or (comp[:, -1].any() and win[1].stop < labels.shape[1])
    if at_edge:
        return None
    tight = bbox(comp)
    if np.hypot(tight[0].stop - tight[0].start, tight[1].stop - tight[1].start) > max_length:
        return None
    skel = skeletonize(comp[tight])
    return 2 * float(np.median(dist[win][tight][skel])) - 1


def remove_small_touching_mask(
    seg: np.ndarray, max_area: float, max_distance: float, classes: tuple[int, ...] = NOT_MASK
) -> np.ndarray:
    """Small components next to the mask become mask: the class is least certain there.

    A same-class component of one of `classes` (default: every class but mask) is
    removed when its area <= max_area, it touches the mask and also another non-mask
    class (an island inside the mask is step 1's business), misses the image border,
    and every pixel lies within max_distance of the mask (max_distance <= 0 disables
    the removal, as in the reference). All classes are judged on the input map.
    """
    out = seg.copy()
    is_mask = seg == MASK
    if max_distance <= 0 or not is_mask.any():
        return out
    near_mask = _dilate3(is_mask)
    found = []  # (labels, candidate pixels) per class
    for c in classes:
        own = seg == c
        if not (own & near_mask).any():
            continue
        n, labels = components(own)
        cand = any_per_label(labels, n, near_mask & own) & ~touches_border(labels, n)
        cand[0] = False
        if cand.any():
            cand &= any_per_label(labels, n, _dilate3(~own & ~is_mask) & own)
        pix = small_components(labels, cand, max_area)
        if pix is not None and pix.any():
            found.append((labels, pix))
    if not found:
        return out
    # Distance to the mask over the candidates' box only: every mask pixel within
    # max_distance of a candidate lies in it, so the test below is exact.
    box = bbox(np.logical_or.reduce([pix for _, pix in found]), margin=int(np.ceil(max_distance)) + 1)
    dist = cv2.distanceTransform((~is_mask[box]).view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5)
    for labels, pix in found:
        in_box = pix[box]
        lab = labels[box][in_box]
        far = np.zeros(lab.max() + 1, np.float32)
        np.maximum.at(far, lab, dist[in_box])
        values = out[box][in_box]
        values[np.take(far <= max_distance, lab)] = MASK
        out[box][in_box] = values
    return out


def smooth_outside(seg: np.ndarray, observed: np.ndarray, open_px: int, close_px: int, erode_px: int) -> np.ndarray:
    """Open, close, then erode the outside+mask region; it becomes outside, outside
    pixels left out become road, and unobserved pixels return to mask.

    Smoothing outside together with the mask keeps the outside/mask border still, so
    only the road side of the outside region moves (the boundary the map needs).
    Pixels farther than the three kernels together from the region's border cannot
    change, so the operations run on the bounding box of that border plus this margin.
    """
    region = ((seg == OUTSIDE) | (seg == MASK)).astype(np.uint8)
    kernels = [ellipse(k) for k in (open_px, close_px, erode_px)]
    margin = sum(k.shape[0] for k in kernels) + 2
    box = bbox(cv2.dilate(region, _BOX3) != cv2.erode(region, _BOX3), margin)
    if box is not None:
        crop = cv2.morphologyEx(region[box], cv2.MORPH_OPEN, kernels[0])
        crop = cv2.morphologyEx(crop, cv2.MORPH_CLOSE, kernels[1])
        region[box] = cv2.erode(crop, kernels[2])
    region = region.astype(bool)
    out = seg.copy()
    out[~region & (seg == OUTSIDE)] = ROAD
    out[region] = OUTSIDE
    out[~observed] = MASK
    return out


def drop_small(mask: np.ndarray, max_area: float) -> np.ndarray:
    """Binary mask without its components of area <= max_area."""
    out = np.zeros(mask.shape, bool)
    box = bbox(mask)
    if box is None:
        return out
    crop = mask[box]
    n, labels = components(crop)
    lab = labels[crop]
    out[box][crop] = np.take(np.bincount(lab, minlength=n) > max_area, lab)
    return out


def skeleton(mask: np.ndarray) -> np.ndarray:
    """Zhang-Suen skeleton (skimage), computed on the bounding box of the mask only."""
    out = np.zeros(mask.shape, bool)
    box = bbox(mask, margin=1)
    if box is not None:
        out[box] = skeletonize(mask[box])
    return out


def lane_skeleton(seg: np.ndarray, dilate_px: int, min_px: float) -> np.ndarray:
    """Lane markings dilated (joins fragments), thinned, without skeleton pieces of <= min_px pixels."""
    lane = seg == LANE
    k = ellipse(dilate_px)
    box = bbox(lane, margin=k.shape[0])
    if box is None:
        return lane
    grown = np.zeros_like(lane)
    grown[box] = cv2.dilate(lane[box].view(np.uint8), k).view(bool)
    return drop_small(skeleton(grown), min_px)


def crosswalk_region(seg: np.ndarray, close_px: int, min_area: float) -> np.ndarray:
    """Crosswalk pixels, closed (close_px > 1 joins zebra stripes into one area), without small parts."""
    cw = seg == CROSSWALK
    if close_px > 1:
        k = ellipse(close_px)
        box = bbox(cw, margin=k.shape[0])  # a closing reaches at most one kernel beyond the set
        if box is not None:
            cw[box] = cv2.morphologyEx(cw[box].view(np.uint8), cv2.MORPH_CLOSE, k).view(bool)
    return drop_small(cw, min_area)


def boundary_skeleton(seg: np.ndarray, min_area: float, include_markings: bool) -> np.ndarray:
    """Road boundary raster: outside pixels on the 3x3 morphological gradient of the road,
    without pieces of <= min_area pixels, thinned.

    include_markings counts lane markings and crosswalks as road surface, so that an
    edge line or a crosswalk reaching the curb does not cut the boundary (the reference
    uses the road class alone).
    """
    road = seg == ROAD
    if include_markings:
        road |= (seg == LANE) | (seg == CROSSWALK)
    grad = cv2.morphologyEx(road.astype(np.uint8), cv2.MORPH_GRADIENT, _BOX3).astype(bool)
    return skeleton(drop_small(grad & (seg == OUTSIDE), min_area))
