"""Mapillary Vistas v1.2 labels (65 classes + unlabeled) and their Vistas v2 counterparts.

The Mask2Former checkpoints published on the model hub (e.g.
facebook/mask2former-swin-large-mapillary-vistas-semantic) are trained on Vistas v1.2; the
paper's segmenter is a Vistas v2 model, which is not public. Every segmenter here outputs v2
fine ids (mapping.semantics.taxonomy) and is remapped to the 6 road classes downstream, so a
v1.2 model's classes are translated to the v2 class they became: the road remap, the
movable-object mask and the cache format stay those of v2.

What v1.2 cannot say, and where its classes land (RoadClass after the v2 remap):
- ``marking--general`` holds every painted marking but zebra crossings: it becomes a lane
  marking (v2 ``marking--discrete--ambiguous``), so arrows, text and stop lines, which the v2
  remap folds into road, are lane markings here;
- ``marking--crosswalk-zebra`` and ``construction--flat--crosswalk-plain`` are crosswalks;
- v1.2 has no road shoulder, driveway, traffic island, road median or road-side classes (those
  areas carry v1.2's road / sidewalk / curb / terrain labels);
- ``human--person`` is v2's individual person, ``object--billboard`` its advertisement sign,
  ``object--traffic-light`` its upright traffic light.

Order and names follow Vistas v1.2's config.json (as Mask2Former's
register_mapillary_vistas.py lists them); ``VISTAS_V12_READABLE`` are the human-readable
names that transformers' converted checkpoints carry in id2label ("Lane Marking - General").
Mask2Former trains on the first 65 (unlabeled is its ignore label).
"""

from __future__ import annotations

import numpy as np

from mapping.semantics.taxonomy import fine_id

# (v1.2 name, readable name, v2 name it becomes)
_TABLE: tuple[tuple[str, str, str], ...] = (
    ("animal--bird", "Bird", "animal--bird"),
    ("animal--ground-animal", "Ground Animal", "animal--ground-animal"),
    ("construction--barrier--curb", "Curb", "construction--barrier--curb"),
    ("construction--barrier--fence", "Fence", "construction--barrier--fence"),
    ("construction--barrier--guard-rail", "Guard Rail", "construction--barrier--guard-rail"),
    ("construction--barrier--other-barrier", "Barrier", "construction--barrier--other-barrier"),
    ("construction--barrier--wall", "Wall", "construction--barrier--wall"),
    ("construction--flat--bike-lane", "Bike Lane", "construction--flat--bike-lane"),
    ("construction--flat--crosswalk-plain", "Crosswalk - Plain", "construction--flat--crosswalk-plain"),
    ("construction--flat--curb-cut", "Curb Cut", "construction--flat--curb-cut"),
    ("construction--flat--parking", "Parking", "construction--flat--parking"),
    ("construction--flat--pedestrian-area", "Pedestrian Area", "construction--flat--pedestrian-area"),
    ("construction--flat--rail-track", "Rail Track", "construction--flat--rail-track"),
    ("construction--flat--road", "Road", "construction--flat--road"),
    ("construction--flat--service-lane", "Service Lane", "construction--flat--service-lane"),
    ("construction--flat--sidewalk", "Sidewalk", "construction--flat--sidewalk"),
    ("construction--structure--bridge", "Bridge", "construction--structure--bridge"),
    ("construction--structure--building", "Building", "construction--structure--building"),
    ("construction--structure--tunnel", "Tunnel", "construction--structure--tunnel"),
    ("human--person", "Person", "human--person--individual"),
    ("human--rider--bicyclist", "Bicyclist", "human--rider--bicyclist"),
    ("human--rider--motorcyclist", "Motorcyclist", "human--rider--motorcyclist"),
    ("human--rider--other-rider", "Other Rider", "human--rider--other-rider"),
    ("marking--crosswalk-zebra", "Lane Marking - Crosswalk", "marking--discrete--crosswalk-zebra"),
    ("marking--general", "Lane Marking - General", "marking--discrete--ambiguous"),
    ("nature--mountain", "Mountain", "nature--mountain"),
    ("nature--sand", "Sand", "nature--sand"),
    ("nature--sky", "Sky", "nature--sky"),
    ("nature--snow", "Snow", "nature--snow"),
    ("nature--terrain", "Terrain", "nature--terrain"),
    ("nature--vegetation", "Vegetation", "nature--vegetation"),
    ("nature--water", "Water", "nature--water"),
    ("object--banner", "Banner", "object--banner"),
    ("object--bench", "Bench", "object--bench"),
    ("object--bike-rack", "Bike Rack", "object--bike-rack"),
    ("object--billboard", "Billboard", "object--sign--advertisement"),
    ("object--catch-basin", "Catch Basin", "object--catch-basin"),
    ("object--cctv-camera", "CCTV Camera", "object--cctv-camera"),
    ("object--fire-hydrant", "Fire Hydrant", "object--fire-hydrant"),
    ("object--junction-box", "Junction Box", "object--junction-box"),
    ("object--mailbox", "Mailbox", "object--mailbox"),
    ("object--manhole", "Manhole", "object--manhole"),
    ("object--phone-booth", "Phone Booth", "object--phone-booth"),
    ("object--pothole", "Pothole", "object--pothole"),
    ("object--street-light", "Street Light", "object--street-light"),
    ("object--support--pole", "Pole", "object--support--pole"),
    ("object--support--traffic-sign-frame", "Traffic Sign Frame", "object--support--traffic-sign-frame"),
    ("object--support--utility-pole", "Utility Pole", "object--support--utility-pole"),
    ("object--traffic-light", "Traffic Light", "object--traffic-light--general-upright"),
    ("object--traffic-sign--back", "Traffic Sign (Back)", "object--traffic-sign--back"),
    ("object--traffic-sign--front", "Traffic Sign (Front)", "object--traffic-sign--front"),
    ("object--trash-can", "Trash Can", "object--trash-can"),
    ("object--vehicle--bicycle", "Bicycle", "object--vehicle--bicycle"),
    ("object--vehicle--boat", "Boat", "object--vehicle--boat"),
    ("object--vehicle--bus", "Bus", "object--vehicle--bus"),
    ("object--vehicle--car", "Car", "object--vehicle--car"),
    ("object--vehicle--caravan", "Caravan", "object--vehicle--caravan"),
    ("object--vehicle--motorcycle", "Motorcycle", "object--vehicle--motorcycle"),
    ("object--vehicle--on-rails", "On Rails", "object--vehicle--on-rails"),
    ("object--vehicle--other-vehicle", "Other Vehicle", "object--vehicle--other-vehicle"),
    ("object--vehicle--trailer", "Trailer", "object--vehicle--trailer"),
    ("object--vehicle--truck", "Truck", "object--vehicle--truck"),
    ("object--vehicle--wheeled-slow", "Wheeled Slow", "object--vehicle--wheeled-slow"),
    ("void--car-mount", "Car Mount", "void--car-mount"),
    ("void--ego-vehicle", "Ego Vehicle", "void--ego-vehicle"),
    ("void--unlabeled", "Unlabeled", "void--unlabeled"),
)  # fmt: skip

VISTAS_V12_NAMES: tuple[str, ...] = tuple(t[0] for t in _TABLE)
VISTAS_V12_READABLE: tuple[str, ...] = tuple(t[1] for t in _TABLE)
NUM_V12_CLASSES = len(VISTAS_V12_NAMES)  # 66: the 65 classes Mask2Former is trained on, then unlabeled
NUM_V12_TRAINED = NUM_V12_CLASSES - 1
assert NUM_V12_CLASSES == 66

# (66,) uint8: v1.2 id -> the v2 fine id it becomes
V12_TO_V2: np.ndarray = np.array([fine_id(t[2]) for t in _TABLE], dtype=np.uint8)


def _key(name: str) -> str:
    return " ".join(name.strip().lower().split())


_BY_KEY: dict[str, int] = {}
for _i, (_name, _readable, _) in enumerate(_TABLE):
    _BY_KEY[_key(_name)] = _BY_KEY[_key(_readable)] = _i
for _i, _name in enumerate(VISTAS_V12_NAMES):  # unique last parts ('car', 'general'), as taxonomy.fine_id
    _last = _name.split("--")[-1]
    if sum(n.split("--")[-1] == _last for n in VISTAS_V12_NAMES) == 1:
        _BY_KEY.setdefault(_key(_last), _i)


def v12_id(name: str) -> int:
    """v1.2 id of a label by its name, readable name or unique last part (case- and space-insensitive)."""
    try:
        return _BY_KEY[_key(name)]
    except KeyError:
        raise KeyError(f"{name!r} is not a Mapillary Vistas v1.2 label") from None
