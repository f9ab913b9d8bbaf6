"""Segmenters: camera image -> fine (Vistas-v2-like) label image.

Kinds (SegmenterConfig.kind, mapping.semantics.factory.make_segmenter):
- synthetic: the stand-in below, for the synthetic world;
- mask2former: a Mapillary Vistas v2 Mask2Former through `transformers`
  (mapping.semantics.mask2former; the `m2f` extra);
- label_dir: precomputed label PNGs (mapping.semantics.label_dir).

Real segmenters (Mask2Former on Vistas v2) see only the RGB image. The synthetic
world's stand-in also sees the renderer's true labels and depth and corrupts them
the way real networks err, so that every later stage meets realistic label noise:

- thin markings (lane paint, zebra stripes) fade into road with distance, more at night;
- class borders jitter (a smooth random displacement field);
- labels bleed across class edges;
- false blobs of wrong ground classes appear;
- movable-object masks are dilated.

strength = 0 returns the true labels unchanged; 1 is a poor network. The output is
always fine ids, so the remap of mapping.semantics.taxonomy is the code path used.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from mapping.semantics.taxonomy import FINE_TO_ROAD_LUT, MOVABLE_IDS, fine_id
from mapping.conventions import RoadClass


@dataclass(frozen=True)
class SegmentRequest:
    """What a segmenter may look at. Only `rgb` exists for real data."""

    rgb: np.ndarray  # (H, W, 3) uint8
    key: str  # stable id of the image (frame token + camera), seeds the stand-in's noise
    true_label: np.ndarray | None = None  # (H, W) uint8 fine ids, synthetic data only
    depth: np.ndarray | None = None  # (H, W) float32 metres, 0 = sky
    night: bool = False
    image_path: str | None = None  # the image's path relative to its dataset root (label_dir, caches)


class Segmenter(Protocol):
    """Maps one image to fine label ids (H, W) uint8."""

    name: str

    def segment(self, request: SegmentRequest) -> np.ndarray: ...


def segment_all(segmenter: Segmenter, requests: list[SegmentRequest]) -> list[np.ndarray]:
    """Every request's labels, batched where the segmenter can (segment_batch), else one by one."""
    batch = getattr(segmenter, "segment_batch", None)
    return list(batch(requests)) if batch is not None else [segmenter.segment(r) for r in requests]


KINDS = ("synthetic", "mask2former", "label_dir")


@dataclass(frozen=True)
class SegmenterConfig:
    """Hydra group `segmenter`."""

    kind: str = "synthetic"  # one of KINDS
    # synthetic: corrupt the renderer's labels
    strength: float = 0.5  # 0 = exact labels
    seed: int = 0
    marking_fade_start_m: float = 12.0  # thin paint starts to be missed beyond this depth
    marking_fade_range_m: float = 25.0  # ... and is mostly gone this much further
    night_factor: float = 2.0  # how much worse thin paint fares at night
    border_jitter_px: float = 1.5  # displacement amplitude at strength 1, fraction of width / 400
    edge_confusion: float = 0.3  # chance per edge pixel at strength 1 to take a neighbour's label
    false_blobs: float = 3.0  # expected false blobs per image at strength 1
    object_dilation_px: float = 4.0  # extra object dilation at strength 1, per 400 px width
    # mask2former
    model: str = ""  # Hugging Face model id or local folder of a Vistas v2 Mask2Former
    revision: str = ""  # model revision (hub ids only); '' = the default branch
    device: str = "auto"  # auto: cuda when present, else cpu
    half: bool = False  # float16 inference (CUDA only)
    batch_size: int = 4
    cache_dir: str = ""  # on-disk label PNG cache keyed by model + image path; '' = none
    progress: bool = True
    # label_dir
    label_dir: str = ""  # root of precomputed fine-label PNGs, mirroring the image paths

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"segmenter.kind: unknown segmenter {self.kind!r}; available: {', '.join(map(repr, KINDS))}")
        if self.kind == "mask2former" and not self.model:
            raise ValueError("segmenter.model: a Mask2Former model id or local path is required for kind 'mask2former'")
        if self.kind == "label_dir" and not self.label_dir:
            raise ValueError("segmenter.label_dir: a folder of label PNGs is required for kind 'label_dir'")
        if self.batch_size < 1:
            raise ValueError(f"segmenter.batch_size: must be >= 1, got {self.batch_size}")
        if not 0.0 <= self.strength <= 1.0:
            raise ValueError(f"segmenter.strength: must be in [0, 1], got {self.strength}")
        for name in ("marking_fade_range_m", "night_factor"):
            if getattr(self, name) <= 0:
                raise ValueError(f"segmenter.{name}: must be > 0, got {getattr(self, name)}")


_ROAD = fine_id("construction--flat--road")
_THIN = np.isin(FINE_TO_ROAD_LUT, [RoadClass.LANE_MARKING, RoadClass.CROSSWALK])
_GROUND = np.isin(FINE_TO_ROAD_LUT, [RoadClass.LANE_MARKING, RoadClass.CROSSWALK, RoadClass.ROAD, RoadClass.OUTSIDE])
_BLOB_IDS = (fine_id("marking--continuous--solid"), fine_id("construction--flat--sidewalk"), _ROAD,
             fine_id("nature--terrain"), fine_id("marking--discrete--crosswalk-zebra"))  # fmt: skip


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], scale_px: float) -> np.ndarray:
    """Zero-mean, unit-std noise with spatial correlation ~scale_px."""
    h, w = shape
    small = rng.standard_normal((max(2, int(h / scale_px) + 2), max(2, int(w / scale_px) + 2))).astype(np.float32)
    field = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return field / max(float(field.std()), 1e-6)


class SyntheticSegmenter:
    """Corrupts true labels like a real network (see module docstring)."""

    name = "synthetic"

    def __init__(self, cfg: SegmenterConfig):
        self.cfg = cfg

    def segment(self, request: SegmentRequest) -> np.ndarray:
        if request.true_label is None:
            raise ValueError(f"SyntheticSegmenter needs true_label for image {request.key!r} (synthetic data only)")
        label = np.asarray(request.true_label)
        if label.dtype != np.uint8 or label.ndim != 2:
            raise ValueError(f"true_label of {request.key!r} must be (H, W) uint8, got {label.shape} {label.dtype}")
        s = self.cfg.strength
        if s == 0.0:
            return label.copy()
        rng = np.random.default_rng([self.cfg.seed, zlib.crc32(request.key.encode())])
        h, w = label.shape
        px = w / 400.0  # corruption sizes are defined at 400 px width
        out = self._fade_thin(label, request, rng, s)
        out = self._dilate_objects(out, s, px)
        out = self._jitter(out, rng, s, px)
        out = self._confuse_edges(out, rng, s)
        return self._false_blobs(out, rng, s, px)

    def _fade_thin(self, label, request, rng, s):
        c = self.cfg
        thin = _THIN[label]
        if not thin.any() or request.depth is None:
            return label.copy()
        depth = np.asarray(request.depth, dtype=np.float32)
        fade = np.clip((depth - c.marking_fade_start_m) / c.marking_fade_range_m, 0.0, 1.0)
        p_miss = np.clip(s * fade * (c.night_factor if request.night else 1.0), 0.0, 1.0)
        # coherent patches: paint is lost in pieces, not as salt-and-pepper
        u = 0.5 * (1.0 + np.tanh(_smooth_noise(rng, label.shape, 6.0 * label.shape[1] / 400.0)))
        out = label.copy()
        out[thin & (u < p_miss)] = _ROAD
        return out

    def _dilate_objects(self, label, s, px):
        k = int(round(s * self.cfg.object_dilation_px * px))
        if k <= 0:
            return label
        movable = np.isin(label, MOVABLE_IDS)
        if not movable.any():
            return label
        size = 2 * k + 1
        grown_ids = cv2.dilate(np.where(movable, label, 0).astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
        grown = cv2.dilate(movable.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))) > 0
        out = label.copy()
        take = grown & ~movable & (grown_ids > 0)
        out[take] = grown_ids[take]
        return out

    def _jitter(self, label, rng, s, px):
        amp = s * self.cfg.border_jitter_px * px
        if amp < 0.25:
            return label
        h, w = label.shape
        scale = 20.0 * px
        dx = _smooth_noise(rng, (h, w), scale) * amp
        dy = _smooth_noise(rng, (h, w), scale) * amp
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        return cv2.remap(label, gx + dx, gy + dy, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)

    def _confuse_edges(self, label, rng, s):
        p = s * self.cfg.edge_confusion
        if p <= 0:
            return label
        shift = rng.integers(-1, 2, size=2)
        neighbour = np.roll(label, tuple(int(v) for v in shift), axis=(0, 1))
        edge = neighbour != label
        flip = edge & (rng.random(label.shape) < p)
        out = label.copy()
        out[flip] = neighbour[flip]
        return out

    def _false_blobs(self, label, rng, s, px):
        n = rng.poisson(s * self.cfg.false_blobs)
        if n == 0:
            return label
        h, w = label.shape
        ground = _GROUND[label]
        ys, xs = np.nonzero(ground)
        if len(ys) == 0:
            return label
        out = label.copy()
        for _ in range(n):
            i = rng.integers(len(ys))
            axes = (max(1, int(rng.uniform(2, 12) * px)), max(1, int(rng.uniform(1, 5) * px)))
            blob = np.zeros((h, w), np.uint8)
            cv2.ellipse(blob, (int(xs[i]), int(ys[i])), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
            sel = (blob > 0) & ground
            out[sel] = _BLOB_IDS[rng.integers(len(_BLOB_IDS))]
        return out
