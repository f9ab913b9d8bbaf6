"""Restricting map elements to the observed area of a BEV mask, for observed-only evaluation.

Follows the reference's `mask_gt` (paper Sec. 4.2, "applying the BEV mask M to the
ground truth, similar to the prediction masking"): each element is resampled to
``split_points`` (= L, 20) points by arc length, split by the mask into runs of at least
``min_points`` (4) vertices whose points and edges are observed, and every run is
resampled to ``split_points`` again. Polygon classes are rings; a cut ring's runs are
closed again by default (``reclose_cut_polygons``), as the reference does, because a
pseudo-label crossing seen in part is the closed contour of its observed part.
Frames and units: ego frame, metres; the mask follows mapping.conventions.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from mapping.conventions import MIN_SUBSEGMENT_POINTS, NUM_POINTS, POLYGON_CLASSES
from mapping.data.records import MapElement
from mapping.eval.elements import ScoredElement
from mapping.geometry import BevMask, MaskSplit, resample_polyline, split_by_mask


def _split(
    elements: Sequence[MapElement | ScoredElement],
    bev_mask: BevMask,
    split_points: int,
    min_points: int,
    reclose_cut_polygons: bool,
) -> MaskSplit:
    closed = [int(e.cls) in POLYGON_CLASSES for e in elements]
    pts = np.stack([resample_polyline(e.points, split_points, closed=c) for e, c in zip(elements, closed)])
    return split_by_mask(
        torch.from_numpy(pts),
        torch.tensor(closed, dtype=torch.bool),
        torch.from_numpy(bev_mask.mask),
        bev_mask.grid,
        min_points=min_points,
        num_points=split_points,
        reclose_cut_polygons=reclose_cut_polygons,
    )


def mask_elements(
    elements: Sequence[MapElement],
    bev_mask: BevMask,
    *,
    split_points: int = NUM_POINTS,
    min_points: int = MIN_SUBSEGMENT_POINTS,
    reclose_cut_polygons: bool = True,
) -> tuple[MapElement, ...]:
    """The observed runs of every element, each a MapElement of its element's class."""
    if not elements:
        return ()
    res = _split(elements, bev_mask, split_points, min_points, reclose_cut_polygons)
    return tuple(
        MapElement(elements[i].cls, p) for i, p in zip(res.source.tolist(), res.points.numpy().astype(np.float64))
    )


def mask_scored_elements(
    elements: Sequence[ScoredElement],
    bev_mask: BevMask,
    *,
    split_points: int = NUM_POINTS,
    min_points: int = MIN_SUBSEGMENT_POINTS,
    reclose_cut_polygons: bool = True,
) -> tuple[ScoredElement, ...]:
    """Predictions restricted to the observed area; every run keeps its prediction's class and score."""
    if not elements:
        return ()
    res = _split(elements, bev_mask, split_points, min_points, reclose_cut_polygons)
    return tuple(
        ScoredElement(elements[i].cls, p, elements[i].score)
        for i, p in zip(res.source.tolist(), res.points.numpy().astype(np.float64))
    )
