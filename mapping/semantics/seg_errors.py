"""Error models of the synthetic segmenter that real networks show (issue 17), each with a switch and a severity.

The stand-in of mapping.semantics.segmenters corrupts each image independently (per-image
noise seeded by the image key), so the reconstruction averages those errors away over the
~30 views of every ground point. A real network's errors are largely systematic: a worn
dash, a low curb or a driveway is misread the same way in every frame and every trip that
sees it. The models below reproduce that.

World-anchored (systematic) models draw from noise fields over the ground in the
location's world frame (the true pose: the paint is worn where it is, not where a trip's
recorded pose puts it), sampled at each pixel's ray hit (depth, intrinsics and the camera's
true pose give its world point), so every view of a ground point agrees:

- bias: the same offsets everywhere: road grows over the curb by road_growth_m, paint is
  read wider (+) or thinner (-) by paint_growth_m;
- curb: road / outside border displaced by a smooth signed offset (spread_m, along-road
  correlation scale_m), lost over stretches (the sidewalk read as road up to lost_depth_m),
  driveways and curb cuts read as road (the boundary follows them);
- paint_confusion: divider <-> road and crossing fragmentation: zebra stripes dropped to
  road in patches, zebra read as lane marking, stop lines / arrows / text read as lane
  marking, a false lane line along the curb;
- worn_paint: lane markings (and, scaled, zebra stripes) missed at every range, in
  patches clustered into worn stretches.

Image-anchored (per frame, independent between frames) models:

- low_light: night and shadow: where the image is dark, paint is missed and road / outside
  swapped near their border, in patches;
- flicker: temporal flicker: every frame gets a few confused patches, an occasional bad
  frame many.

Region sizes are metres on the ground; image-space patch sizes are pixels at 400 px image
width (the stand-in's convention). A switched-off model draws nothing, so with every switch
off the segmenter's output is bit-identical to the stand-in without these models.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, fields

import cv2
import numpy as np
from scipy import ndimage
from scipy.special import ndtr, ndtri

from mapping.conventions import RoadClass
from mapping.semantics.taxonomy import FINE_TO_ROAD_LUT, VISTAS_V2_NAMES, fine_id

ROAD_ID = fine_id("construction--flat--road")
SOLID_ID = fine_id("marking--continuous--solid")
_LANE = FINE_TO_ROAD_LUT == RoadClass.LANE_MARKING
_XWALK = FINE_TO_ROAD_LUT == RoadClass.CROSSWALK
_PAINT = _LANE | _XWALK
_ROADCLASS = FINE_TO_ROAD_LUT == RoadClass.ROAD
_CARRIAGEWAY = _PAINT | _ROADCLASS
_OUTSIDE = FINE_TO_ROAD_LUT == RoadClass.OUTSIDE
_DRIVEWAY = np.isin(np.arange(256), [fine_id("driveway"), fine_id("curb-cut")])
# paint that the remap puts into road (stop lines, arrows, text, give-way): a network may call it lane marking
_OTHER_PAINT = np.isin(np.arange(256), [i for i, n in enumerate(VISTAS_V2_NAMES)
                                        if n.startswith("marking") and FINE_TO_ROAD_LUT[i] == RoadClass.ROAD])
# streams of the models' generators / noise fields (one per model, so one model never shifts another's draws)
_STREAM = {"bias": 1, "curb": 2, "paint_confusion": 3, "worn_paint": 4, "low_light": 5, "flicker": 6}


def _check(obj, name: str, lo: float | None = 0.0, hi: float | None = None) -> None:
    v = getattr(obj, name)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise ValueError(f"segmenter.{obj.GROUP}.{name}: must be a number, got {v!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        rng = f"[{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]"
        raise ValueError(f"segmenter.{obj.GROUP}.{name}: must be in {rng}, got {v}")


class _Model:
    """Shared validation: severity in [0, 1], fractions in [0, 1], sizes >= 0 (signed fields listed in SIGNED)."""

    GROUP = ""
    FRACTIONS: tuple[str, ...] = ()
    POSITIVE: tuple[str, ...] = ()
    SIGNED: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"segmenter.{self.GROUP}.enabled: must be a bool, got {self.enabled!r}")
        for f in fields(self):  # type: ignore[arg-type]
            if f.name == "enabled":
                continue
            if f.name == "severity" or f.name in self.FRACTIONS:
                _check(self, f.name, 0.0, 1.0)
            elif f.name in self.SIGNED:
                _check(self, f.name, None, None)
            else:
                _check(self, f.name, 0.0)
        for name in self.POSITIVE:
            if not getattr(self, name) > 0:
                raise ValueError(f"segmenter.{self.GROUP}.{name}: must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class BiasConfig(_Model):
    """Systematic offsets, the same everywhere (severity scales both)."""

    GROUP = "bias"
    SIGNED = ("road_growth_m", "paint_growth_m")
    enabled: bool = False
    severity: float = 0.5
    road_growth_m: float = 0.4  # road read beyond the curb line (+) or short of it (-), metres at severity 1
    paint_growth_m: float = -0.06  # paint read wider (+) or thinner (-), metres at severity 1


@dataclass(frozen=True)
class CurbConfig(_Model):
    """Road / outside border displaced, lost over stretches, driveways and curb cuts read as road."""

    GROUP = "curb"
    FRACTIONS = ("lost_fraction", "driveway_fraction")
    POSITIVE = ("scale_m", "driveway_scale_m")
    enabled: bool = False
    severity: float = 0.5
    spread_m: float = 0.8  # std of the signed border offset at severity 1
    scale_m: float = 6.0  # correlation length of the offset along the border
    lost_fraction: float = 0.3  # of the border where the sidewalk is read as road, at severity 1 ...
    lost_depth_m: float = 2.5  # ... this far beyond the curb
    driveway_fraction: float = 0.7  # of driveways / curb cuts read as road at severity 1
    driveway_scale_m: float = 4.0  # patch size of that choice (about one driveway)


@dataclass(frozen=True)
class PaintConfusionConfig(_Model):
    """Divider <-> road confusion and crossing fragmentation (fractions of the area at severity 1)."""

    GROUP = "paint_confusion"
    FRACTIONS = ("crossing_drop", "crossing_as_lane", "markings_as_lane", "edge_as_lane")
    POSITIVE = ("scale_m",)
    enabled: bool = False
    severity: float = 0.5
    crossing_drop: float = 0.6  # zebra area read as road (the crossing falls apart into pieces)
    crossing_as_lane: float = 0.4  # zebra area read as lane marking
    markings_as_lane: float = 0.6  # stop lines, arrows, text read as lane marking
    edge_as_lane: float = 0.4  # of the curb line where a false lane line runs along the road edge ...
    edge_width_m: float = 0.2  # ... this wide
    scale_m: float = 1.2  # patch size on the ground


@dataclass(frozen=True)
class WornPaintConfig(_Model):
    """Worn or faded paint missed at every range, in patches clustered into worn stretches."""

    GROUP = "worn_paint"
    FRACTIONS = ("crosswalk_factor", "clustering")
    POSITIVE = ("scale_m", "stretch_m")
    enabled: bool = False
    severity: float = 0.5  # fraction of the lane-marking area missed
    crosswalk_factor: float = 0.5  # zebra stripes (wider, brighter) are missed this fraction as often
    scale_m: float = 1.5  # patch size (about a dash)
    stretch_m: float = 25.0  # worn stretches: the patch rate varies over this length ...
    clustering: float = 0.6  # ... this much (0: uniform; the mean fraction stays severity)


@dataclass(frozen=True)
class LowLightConfig(_Model):
    """Night and shadow: errors where the image is dark (luminance of the RGB, box-blurred)."""

    GROUP = "low_light"
    FRACTIONS = ("dark_level", "border_swap")
    POSITIVE = ("dark_level", "patch_px")
    enabled: bool = False
    severity: float = 0.5
    dark_level: float = 0.45  # luminance in [0, 1] below which the network starts to fail; black = fully
    border_swap: float = 0.5  # road / outside swap rate near their border, relative to the paint miss rate
    border_px: float = 6.0  # width of that band, pixels at 400 px
    patch_px: float = 8.0  # patch size, pixels at 400 px


@dataclass(frozen=True)
class FlickerConfig(_Model):
    """Temporal flicker: per-frame confused patches (lane / crosswalk -> road, road <-> outside)."""

    GROUP = "flicker"
    FRACTIONS = ("base_fraction", "bad_frame_prob", "bad_fraction")
    POSITIVE = ("patch_px",)
    enabled: bool = False
    severity: float = 0.5
    base_fraction: float = 0.04  # of the ground area confused in every frame at severity 1
    bad_frame_prob: float = 0.25  # chance of a bad frame at severity 1 ...
    bad_fraction: float = 0.3  # ... which confuses this much more
    patch_px: float = 24.0  # patch size, pixels at 400 px


WORLD_MODELS = ("bias", "curb", "paint_confusion", "worn_paint")
IMAGE_MODELS = ("low_light", "flicker")
MODEL_CONFIGS = {"bias": BiasConfig, "curb": CurbConfig, "paint_confusion": PaintConfusionConfig,
                 "worn_paint": WornPaintConfig, "low_light": LowLightConfig, "flicker": FlickerConfig}


@dataclass(frozen=True)
class GroundPoints:
    """World points of an image's ray hits."""

    xyz: np.ndarray  # (H, W, 3) float64 world metres (0 where invalid)
    valid: np.ndarray  # (H, W) bool: the ray hit something (depth > 0)


def ground_points(depth: np.ndarray, intrinsics: np.ndarray, cam_to_world: np.ndarray) -> GroundPoints:
    """World points of every pixel from z-depth (metres along the optical axis, 0 = sky), K and the camera pose.

    OpenCV camera frame, pixel centres at index + 0.5 (mapping.conventions).
    """
    depth = np.asarray(depth, dtype=np.float64)
    k = np.asarray(intrinsics, dtype=np.float64)
    pose = np.asarray(cam_to_world, dtype=np.float64)
    if depth.ndim != 2 or k.shape != (3, 3) or pose.shape != (4, 4):
        raise ValueError(f"ground_points: depth (H, W), intrinsics (3, 3), cam_to_world (4, 4) expected, got "
                         f"{depth.shape}, {k.shape}, {pose.shape}")
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(k).T  # (H, W, 3), z = 1
    cam = rays * depth[..., None]
    valid = np.isfinite(depth) & (depth > 0)
    xyz = np.where(valid[..., None], cam @ pose[:3, :3].T + pose[:3, 3], 0.0)
    return GroundPoints(xyz, valid)


def world_seed(seed: int, location: str, model: str) -> int:
    """Seed of a model's world noise: one field per (segmenter seed, location, model), shared by every image."""
    return (int(seed) * 1_000_003 + zlib.crc32(location.encode()) * 31 + _STREAM[model]) % (2**63)


def _hash_normal(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """N(0, 1) value per integer lattice point (splitmix64 of the point and seed; deterministic everywhere)."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) ^ (iy.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F))
        h ^= np.uint64(seed) * np.uint64(0x165667B19E3779F9)
        h ^= h >> np.uint64(30)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(27)
        h *= np.uint64(0x94D049BB133111EB)
        h ^= h >> np.uint64(31)
    u = ((h >> np.uint64(11)).astype(np.float64) + 0.5) / float(1 << 53)
    return ndtri(u)


def world_normal(xy: np.ndarray, scale_m: float, seed: int) -> np.ndarray:
    """Smooth N(0, 1) noise over world xy (..., 2) with correlation length ~scale_m.

    Value noise: Gaussian lattice values every scale_m, smoothstep-interpolated and divided by the
    interpolation weights' norm, so every point is exactly N(0, 1) (fractions below a threshold
    are exact in expectation) and the field is continuous.
    """
    g = np.asarray(xy, dtype=np.float64) / scale_m
    i0 = np.floor(g)
    f = g - i0
    w = f * f * (3.0 - 2.0 * f)
    ix, iy = i0[..., 0].astype(np.int64), i0[..., 1].astype(np.int64)
    wx, wy = w[..., 0], w[..., 1]
    n = ((1 - wx) * (1 - wy) * _hash_normal(ix, iy, seed) + wx * (1 - wy) * _hash_normal(ix + 1, iy, seed)
         + (1 - wx) * wy * _hash_normal(ix, iy + 1, seed) + wx * wy * _hash_normal(ix + 1, iy + 1, seed))
    return n / np.sqrt(((1 - wx) ** 2 + wx**2) * ((1 - wy) ** 2 + wy**2))


def _world_uniform(geom: GroundPoints, scale_m: float, seed: int) -> np.ndarray:
    """U(0, 1) world noise at the image's ray hits; 1 (never below a rate) where a ray hit nothing."""
    return np.where(geom.valid, ndtr(world_normal(geom.xyz[..., :2], scale_m, seed)), 1.0)


def grow(label: np.ndarray, src: np.ndarray, dst: np.ndarray, amount_m, geom: GroundPoints,
         new_id: int | None = None) -> np.ndarray:
    """dst pixels whose nearest src pixel (in the image) lies within amount_m on the ground take new_id
    (None: that src pixel's id). amount_m: a scalar or (H, W) metres; the image-nearest pixel stands in for
    the metric nearest, exact at the border and an over-estimate of the distance far from it."""
    amount = np.broadcast_to(np.asarray(amount_m, dtype=np.float64), label.shape)
    cand = dst & geom.valid & (amount > 0)
    if not src.any() or not cand.any():
        return label
    iy, ix = ndimage.distance_transform_edt(~src, return_distances=False, return_indices=True)
    d = np.linalg.norm(geom.xyz - geom.xyz[iy, ix], axis=-1)
    take = cand & geom.valid[iy, ix] & (d < amount)
    out = label.copy()
    out[take] = label[iy, ix][take] if new_id is None else new_id
    return out


def apply_bias(label: np.ndarray, geom: GroundPoints, c: BiasConfig) -> np.ndarray:
    road = c.severity * c.road_growth_m
    if road > 0:
        label = grow(label, _CARRIAGEWAY[label], _OUTSIDE[label], road, geom, ROAD_ID)
    elif road < 0:
        label = grow(label, _OUTSIDE[label], _ROADCLASS[label], -road, geom)
    paint = c.severity * c.paint_growth_m
    if paint > 0:
        label = grow(label, _PAINT[label], _ROADCLASS[label], paint, geom)
    elif paint < 0:
        label = grow(label, _ROADCLASS[label], _PAINT[label], -paint, geom, ROAD_ID)
    return label


def apply_curb(label: np.ndarray, geom: GroundPoints, c: CurbConfig, seed: int) -> np.ndarray:
    s = c.severity
    xy = geom.xyz[..., :2]
    offset = s * c.spread_m * world_normal(xy, c.scale_m, seed)
    lost = _world_uniform(geom, c.scale_m, seed + 1) < s * c.lost_fraction
    offset = np.where(lost, np.maximum(offset, c.lost_depth_m), offset)
    out = grow(label, _CARRIAGEWAY[label], _OUTSIDE[label], np.maximum(offset, 0.0), geom, ROAD_ID)
    out = grow(out, _OUTSIDE[out], _ROADCLASS[out] & _ROADCLASS[label], np.maximum(-offset, 0.0), geom)
    drive = _DRIVEWAY[out] & (_world_uniform(geom, c.driveway_scale_m, seed + 2) < s * c.driveway_fraction)
    if drive.any():
        out = out.copy() if out is label else out  # grow returns its input when it changes nothing
        out[drive] = ROAD_ID
    return out


def apply_paint_confusion(label: np.ndarray, geom: GroundPoints, c: PaintConfusionConfig, seed: int) -> np.ndarray:
    s = c.severity
    out = label.copy()
    xw = _XWALK[label]
    drop = xw & (_world_uniform(geom, c.scale_m, seed) < s * c.crossing_drop)
    out[drop] = ROAD_ID
    out[xw & ~drop & (_world_uniform(geom, c.scale_m, seed + 1) < s * c.crossing_as_lane)] = SOLID_ID
    out[_OTHER_PAINT[label] & (_world_uniform(geom, c.scale_m, seed + 2) < s * c.markings_as_lane)] = SOLID_ID
    edge = _world_uniform(geom, 4.0 * c.scale_m, seed + 3) < s * c.edge_as_lane  # along-road stretches
    return grow(out, _OUTSIDE[out], _ROADCLASS[out], np.where(edge, c.edge_width_m, 0.0), geom, SOLID_ID)


def apply_worn_paint(label: np.ndarray, geom: GroundPoints, c: WornPaintConfig, seed: int) -> np.ndarray:
    xy = geom.xyz[..., :2]
    a = np.sqrt(1.0 - c.clustering**2)
    n = a * world_normal(xy, c.scale_m, seed) + c.clustering * world_normal(xy, c.stretch_m, seed + 1)  # N(0, 1)
    u = np.where(geom.valid, ndtr(n), 1.0)
    out = label.copy()
    out[(_LANE[label] & (u < c.severity)) | (_XWALK[label] & (u < c.severity * c.crosswalk_factor))] = ROAD_ID
    return out


def image_rng(seed: int, key: str, model: str) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32(key.encode()), _STREAM[model]])


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], scale_px: float) -> np.ndarray:
    """Zero-mean, unit-std image noise with spatial correlation ~scale_px."""
    h, w = shape
    small = rng.standard_normal((max(2, int(h / scale_px) + 2), max(2, int(w / scale_px) + 2))).astype(np.float32)
    field = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return field / max(float(field.std()), 1e-6)


def _patches(rng: np.random.Generator, shape: tuple[int, int], scale_px: float) -> np.ndarray:
    """U(0, 1) smooth image noise: coherent patches of about scale_px."""
    return ndtr(smooth_noise(rng, shape, scale_px))


def luminance(rgb: np.ndarray, blur_px: int) -> np.ndarray:
    """(H, W) luminance in [0, 1] (Rec. 601 of gamma-encoded RGB), box-blurred over blur_px."""
    lum = (np.asarray(rgb, dtype=np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)) / 255.0
    k = max(int(blur_px), 1)
    return cv2.blur(lum, (k, k)) if k > 1 else lum


def apply_low_light(label: np.ndarray, rgb: np.ndarray, c: LowLightConfig, rng: np.random.Generator) -> np.ndarray:
    px = label.shape[1] / 400.0
    dark = np.clip((c.dark_level - luminance(rgb, round(5 * px))) / c.dark_level, 0.0, 1.0)
    p = c.severity * dark
    out = label.copy()
    out[_PAINT[label] & (_patches(rng, label.shape, c.patch_px * px) < p)] = ROAD_ID
    road, outside = _CARRIAGEWAY[label], _OUTSIDE[label]
    k = 2 * max(int(round(c.border_px * px)), 1) + 1
    kernel = np.ones((k, k), np.uint8)
    band = (cv2.dilate(road.astype(np.uint8), kernel) > 0) & (cv2.dilate(outside.astype(np.uint8), kernel) > 0)
    swap = band & (_patches(rng, label.shape, c.patch_px * px) < c.border_swap * p)
    out[swap & _ROADCLASS[label]] = fine_id("sidewalk")
    out[swap & outside] = ROAD_ID
    return out


def apply_flicker(label: np.ndarray, c: FlickerConfig, rng: np.random.Generator) -> np.ndarray:
    bad = rng.random() < c.severity * c.bad_frame_prob
    frac = c.severity * (c.base_fraction + (c.bad_fraction if bad else 0.0))
    if frac <= 0:
        return label
    hit = _patches(rng, label.shape, c.patch_px * label.shape[1] / 400.0) < frac
    out = label.copy()
    out[hit & _PAINT[label]] = ROAD_ID
    out[hit & _ROADCLASS[label]] = fine_id("sidewalk")
    out[hit & _OUTSIDE[label]] = ROAD_ID
    return out
