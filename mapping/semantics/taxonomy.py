"""Fine label ids (a Mapillary-Vistas-v2-like set of 123 ids) and their remap to the 6 road classes.

The synthetic world renders fine ids from this table, so the remap used in production
(a Vistas v2 segmenter's output -> mapping.conventions.RoadClass) is the code path
every run goes through. Id numbering follows the Vistas v2.0 label list
(0-indexed, 'void--unlabeled' last).
"""

from __future__ import annotations

import cv2
import numpy as np

from mapping.conventions import RoadClass

VISTAS_V2_NAMES: tuple[str, ...] = (
    "animal--bird", "animal--ground-animal",
    "construction--barrier--ambiguous", "construction--barrier--concrete-block", "construction--barrier--curb",
    "construction--barrier--fence", "construction--barrier--guard-rail", "construction--barrier--other-barrier",
    "construction--barrier--road-median", "construction--barrier--road-side", "construction--barrier--separator",
    "construction--barrier--temporary", "construction--barrier--wall",
    "construction--flat--bike-lane", "construction--flat--crosswalk-plain", "construction--flat--curb-cut",
    "construction--flat--driveway", "construction--flat--parking", "construction--flat--parking-aisle",
    "construction--flat--pedestrian-area", "construction--flat--rail-track", "construction--flat--road",
    "construction--flat--road-shoulder", "construction--flat--service-lane", "construction--flat--sidewalk",
    "construction--flat--traffic-island",
    "construction--structure--bridge", "construction--structure--building", "construction--structure--garage",
    "construction--structure--tunnel",
    "human--person--individual", "human--person--person-group", "human--rider--bicyclist",
    "human--rider--motorcyclist", "human--rider--other-rider",
    "marking--continuous--dashed", "marking--continuous--solid", "marking--continuous--zigzag",
    "marking--discrete--ambiguous", "marking--discrete--arrow--left", "marking--discrete--arrow--other",
    "marking--discrete--arrow--right", "marking--discrete--arrow--split-left",
    "marking--discrete--arrow--split-right", "marking--discrete--arrow--straight",
    "marking--discrete--crosswalk-zebra", "marking--discrete--give-way-row", "marking--discrete--give-way-single",
    "marking--discrete--hatched--chevron", "marking--discrete--hatched--diagonal",
    "marking--discrete--other-marking", "marking--discrete--stop-line", "marking--discrete--symbol--bicycle",
    "marking--discrete--symbol--other", "marking--discrete--text",
    "marking-only--continuous--dashed", "marking-only--discrete--crosswalk-zebra",
    "marking-only--discrete--other-marking", "marking-only--discrete--text",
    "nature--mountain", "nature--sand", "nature--sky", "nature--snow", "nature--terrain", "nature--vegetation",
    "nature--water",
    "object--banner", "object--bench", "object--bike-rack", "object--catch-basin", "object--cctv-camera",
    "object--fire-hydrant", "object--junction-box", "object--mailbox", "object--manhole", "object--parking-meter",
    "object--phone-booth", "object--pothole", "object--sign--advertisement", "object--sign--ambiguous",
    "object--sign--back", "object--sign--information", "object--sign--other", "object--sign--store",
    "object--street-light", "object--support--pole", "object--support--pole-group",
    "object--support--traffic-sign-frame", "object--support--utility-pole", "object--traffic-cone",
    "object--traffic-light--general-horizontal", "object--traffic-light--general-single",
    "object--traffic-light--general-upright", "object--traffic-light--other", "object--traffic-light--pedestrians",
    "object--traffic-sign--ambiguous", "object--traffic-sign--back", "object--traffic-sign--direction-back",
    "object--traffic-sign--direction-front", "object--traffic-sign--front",
    "object--traffic-sign--information-parking", "object--traffic-sign--temporary-back",
    "object--traffic-sign--temporary-front", "object--trash-can",
    "object--vehicle--bicycle", "object--vehicle--boat", "object--vehicle--bus", "object--vehicle--car",
    "object--vehicle--caravan", "object--vehicle--motorcycle", "object--vehicle--on-rails",
    "object--vehicle--other-vehicle", "object--vehicle--trailer", "object--vehicle--truck",
    "object--vehicle--vehicle-group", "object--vehicle--wheeled-slow", "object--water-valve",
    "void--car-mount", "void--dynamic", "void--ego-vehicle", "void--ground", "void--static", "void--unlabeled",
)  # fmt: skip
NUM_FINE_CLASSES = len(VISTAS_V2_NAMES)
assert NUM_FINE_CLASSES == 123


def fine_id(name: str) -> int:
    """Id of a fine label by its full name or its unique last part ('car', 'sky', 'road')."""
    if name in VISTAS_V2_NAMES:
        return VISTAS_V2_NAMES.index(name)
    hits = [i for i, n in enumerate(VISTAS_V2_NAMES) if n.split("--")[-1] == name]
    if len(hits) != 1:
        raise KeyError(f"fine label {name!r} is {'ambiguous' if hits else 'unknown'}")
    return hits[0]


# Reference remap of Vistas v2 ids to the road taxonomy (REFERENCE.md; id 23 included on purpose).
_LANE_MARKING = (10, 35, 36, 37, 38, 55)
_CROSSWALK = (14, 45, 56)
_ROAD = (13, 21, 22, 23, *range(39, 45), 46, 47, *range(50, 55), 57, 58, 69, 74)
_OUTSIDE = (4, 8, 9, 15, 16, 24, 25, 48, 49, 63)
# Movable objects are dilated before masking: a segmenter's object borders bleed.
MOVABLE_IDS: tuple[int, ...] = (0, 1, *range(30, 35), *range(104, 116), 117, 118, 119)
_MASK_STATIC = (26, 27, 28, 29, 59, 61, 62, 64, 65, 122)


def _build_lut() -> np.ndarray:
    lut = np.full(256, int(RoadClass.BACKGROUND), dtype=np.uint8)
    for ids, cls in (
        (MOVABLE_IDS + _MASK_STATIC, RoadClass.MASK),
        (_LANE_MARKING, RoadClass.LANE_MARKING),
        (_CROSSWALK, RoadClass.CROSSWALK),
        (_ROAD, RoadClass.ROAD),
        (_OUTSIDE, RoadClass.OUTSIDE),
    ):
        lut[list(ids)] = int(cls)
    lut[NUM_FINE_CLASSES:] = int(RoadClass.MASK)  # ids a model cannot produce: treat as unknown
    return lut


FINE_TO_ROAD_LUT = _build_lut()


def remap_to_road(fine: np.ndarray, movable_dilation_px: int = 0, mask_bottom_fraction: float = 0.0) -> np.ndarray:
    """Fine ids (H, W) uint8 -> road classes (H, W) uint8.

    movable_dilation_px grows the movable-object mask (the reference uses ~10 px at
    800 px width); mask_bottom_fraction masks the bottom rows (ego body in the rear camera).
    """
    fine = np.asarray(fine)
    if fine.ndim != 2 or fine.dtype != np.uint8:
        raise ValueError(f"fine labels must be an (H, W) uint8 array, got {fine.shape} {fine.dtype}")
    out = FINE_TO_ROAD_LUT[fine]
    if movable_dilation_px > 0:
        movable = np.isin(fine, MOVABLE_IDS).astype(np.uint8)
        k = 2 * movable_dilation_px + 1
        grown = cv2.dilate(movable, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        out[grown > 0] = int(RoadClass.MASK)
    if mask_bottom_fraction > 0:
        rows = int(round(mask_bottom_fraction * fine.shape[0]))
        if rows:
            out[-rows:] = int(RoadClass.MASK)
    return out
