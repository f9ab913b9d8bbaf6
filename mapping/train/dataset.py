"""Keyframe samples -> model inputs and training targets (one Batch per step).

A sample is one keyframe with its surround cameras (in the Sample's camera order).
Targets are either the world's GT map (data.targets=gt; every BEV cell observed) or a
pseudo-label from a label store (data.targets=pseudo; vectors + observed mask + coverage,
samples with coverage < data.min_coverage dropped). With data.centerlines the element
targets also hold lane centrelines (CENTERLINE_CLASS; centerline_targets), for a model of
num_classes 4; BEV and PV seg targets stay the 3 map classes. Coordinates and rasters:
- label_points: normalised (u, v) = normalize_points(x, y) of the ego frame, L points,
  polygons closed (mapping.train.targets);
- bev_seg / bev_seg_valid on the model BEV grid; bev_mask on MASK_SPLIT_SHAPE
  (= DICE_LOSS_SHAPE, 256 x 128), the raster the mask-aware assignment and Dice use;
  all rows along -x, columns along -y (mapping.conventions);
- pv_seg / pv_valid / depth per camera at the feature stride (mapping.train.camera_targets).
Augmentation (training only) is drawn from a generator seeded by (seed, epoch, index), so
a sample's augmentation does not depend on the number of workers or processes.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from mapping.conventions import ELEMENT_CLASS_NAMES, MASK_SPLIT_SHAPE, NUM_POINTS, BevGrid, RoadClass
from mapping.data.io import DataError, read_depth, read_image
from mapping.data.lidar import read_lidar
from mapping.data.records import Sample, VectorMap
from mapping.data.store import WorldStore
from mapping.labels.segment_cache import read_segmentation
from mapping.labels.store import LabelStore
from mapping.model.view_transform import DepthBins
from mapping.semantics.segmenters import Segmenter, SegmentRequest
from mapping.semantics.taxonomy import remap_to_road
from mapping.train import augment as aug
from mapping.train.camera_targets import depth_targets, pv_targets_from_labels, pv_targets_projected
from mapping.train.config import DataConfig
from mapping.train.targets import NUM_CLASSES, element_targets, rasterize_bev_seg, resample_mask

log = logging.getLogger("mapping.train")


@dataclass(frozen=True)
class TargetSpec:
    """The shapes a model needs its targets in (MapModel: feature_stride, size_divisor, bev_grid, depth_bins)."""

    feature_stride: int
    size_divisor: int
    bev_grid: BevGrid
    depth_bins: DepthBins
    num_points: int = NUM_POINTS
    mask_shape: tuple[int, int] = MASK_SPLIT_SHAPE
    num_classes: int = NUM_CLASSES  # of the model's class head: 4 when it predicts centrelines

    @staticmethod
    def of(model) -> "TargetSpec":
        return TargetSpec(
            model.feature_stride, model.size_divisor, model.bev_grid, model.depth_bins, model.cfg.decoder.num_points,
            num_classes=model.cfg.num_classes,
        )  # fmt: skip

    def feature_shape(self, image_hw: tuple[int, int]) -> tuple[int, int]:
        d, s = self.size_divisor, self.feature_stride
        return (-(-image_hw[0] // d) * d // s, -(-image_hw[1] // d) * d // s)


@dataclass(frozen=True)
class Keyframe:
    """A Sample with the per-camera references the targets need beyond the Sample record."""

    sample: Sample
    labels: dict[str, str]  # camera -> true fine label image (world-relative); {} when none
    depths: dict[str, str]  # camera -> rendered depth image; {} when none
    night: bool = False
    lidar_to_ego: np.ndarray | None = None  # (4, 4) when Sample.lidar holds sensor-frame points (nuScenes)


def keyframes(store: WorldStore, split: str | None) -> tuple[Keyframe, ...]:
    """Every keyframe of a split with its label / depth image references."""
    frames = {}
    for trip in store.trips(split):
        for f in trip.keyframes:
            frames[f.token] = (f, trip.time_of_day == "night")
    out = []
    for s in store.samples(split):
        f, night = frames[s.token]
        out.append(Keyframe(s, dict(f.labels), dict(f.depths), night, f.lidar_to_ego))
    return tuple(out)


@dataclass(frozen=True)
class Batch:
    """Model inputs and targets of B samples with N cameras (tensors; see the module docstring)."""

    tokens: tuple[str, ...]
    images: torch.Tensor  # (B, N, 3, H, W) float32 RGB in [0, 1]
    intrinsics: torch.Tensor  # (B, N, 3, 3) of the stored images
    cam_to_ego: torch.Tensor  # (B, N, 4, 4)
    img_aug: torch.Tensor  # (B, N, 3, 3) stored -> input pixels
    label_classes: torch.Tensor  # (B, G) int64 MapClass, -1 = padding
    label_points: torch.Tensor  # (B, G, L, 2) float32 normalised
    bev_seg: torch.Tensor  # (B, 3, Hb, Wb) float32 0/1
    bev_seg_valid: torch.Tensor  # (B, Hb, Wb) bool observed cells of the model BEV grid
    bev_mask: torch.Tensor  # (B, Hm, Wm) bool observed cells at mask_shape
    pv_seg: torch.Tensor  # (B, N, 3, h, w) float32 0/1
    pv_valid: torch.Tensor  # (B, N, h, w) bool
    depth: torch.Tensor  # (B, N, h, w) int64 depth bin, -1 = none
    coverage: torch.Tensor  # (B,) float32 BEV coverage of the targets (1 for GT)

    def _map(self, fn) -> "Batch":
        tensors = {f.name: fn(getattr(self, f.name)) for f in fields(self) if f.name != "tokens"}
        return Batch(tokens=self.tokens, **tensors)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> "Batch":
        return self._map(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> "Batch":
        """Called by DataLoader(pin_memory=True): page-locked tensors for asynchronous copies."""
        return self._map(lambda t: t.pin_memory())

    @property
    def size(self) -> int:
        return len(self.tokens)

    def labels(self, b: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample b's (G_b,) classes and (G_b, L, 2) points without padding."""
        keep = self.label_classes[b] >= 0
        return self.label_classes[b][keep], self.label_points[b][keep]


def padded_labels(items: Sequence[dict[str, np.ndarray | str]]) -> tuple[np.ndarray, np.ndarray]:
    """(B, G) int64 classes (-1 = padding) and (B, G, L, 2) points of MapDataset items, G their largest count."""
    g = max(len(it["label_classes"]) for it in items)
    classes = np.full((len(items), g), -1, np.int64)
    points = np.zeros((len(items), g, *items[0]["label_points"].shape[1:]), np.float32)
    for b, it in enumerate(items):
        n = len(it["label_classes"])
        classes[b, :n], points[b, :n] = it["label_classes"], it["label_points"]
    return classes, points


def collate(items: Sequence[dict[str, np.ndarray | str]]) -> Batch:
    """Stack per-sample arrays (MapDataset items) into a Batch, padding labels to the largest G."""
    if not items:
        raise ValueError("collate needs at least one sample")
    classes, points = padded_labels(items)

    def stack(key: str) -> torch.Tensor:
        return torch.from_numpy(np.stack([it[key] for it in items]))

    images = stack("images").permute(0, 1, 4, 2, 3).float().div_(255.0)
    names = ("intrinsics", "cam_to_ego", "img_aug", "bev_seg", "bev_seg_valid", "bev_mask")
    names += ("pv_seg", "pv_valid", "depth", "coverage")
    return Batch(
        tokens=tuple(str(it["token"]) for it in items),
        images=images,
        label_classes=torch.from_numpy(classes),
        label_points=torch.from_numpy(points),
        **{k: stack(k) for k in names},
    )


class MapDataset(Dataset):
    """Keyframes of one split with GT or pseudo-label targets; items are dicts of numpy arrays for `collate`."""

    def __init__(
        self,
        root: str | Path,
        frames: Sequence[Keyframe],
        cfg: DataConfig,
        spec: TargetSpec,
        *,
        label_store: LabelStore | None = None,
        train: bool = True,
        segmenter: Segmenter | None = None,
        segmentations: Mapping[str, Path] | None = None,
        seed: int = 0,
        centerlines: Mapping[str, VectorMap] | None = None,
    ):
        """segmentations: trip token -> its folder of cached road-class images (mapping.labels.segment_cache),
        read for pv_labels=segmenter instead of running `segmenter` on the fly. centerlines: token ->
        CENTERLINE_CLASS elements in its ego frame (centerline_targets), needed with data.centerlines."""
        self.root, self.cfg, self.spec, self.train, self.seed = Path(root), cfg, spec, train, seed
        self.centerlines = _check_centerlines(cfg, spec, centerlines)
        self.label_store, self.segmenter, self.segmentations = label_store, segmenter, segmentations
        self.unlabelled: tuple[str, ...] = ()  # keyframes of the split without a label in label_store
        if label_store is not None:
            self.unlabelled = _check_unlabelled([k.sample.token for k in frames], label_store, cfg.max_unlabelled)
            kept = set(label_store.tokens_with_coverage(cfg.min_coverage, [k.sample.token for k in frames]))
            frames = [k for k in frames if k.sample.token in kept]
        if train and cfg.max_samples:
            frames = list(frames)[: cfg.max_samples]
        self.frames = tuple(frames)
        if not self.frames:
            raise ValueError(
                "no samples left: the split is empty"
                + (f" or no label in {label_store.root} has coverage >= {cfg.min_coverage}" if label_store else "")
            )
        if self.centerlines is not None:
            lacking = [k.sample.token for k in self.frames if k.sample.token not in self.centerlines]
            if lacking:  # a centreline store made for other groups or splits
                raise DataError(f"no centreline targets for {len(lacking)} samples: {lacking[:3]}")
        if cfg.pv_targets == "labels" and cfg.pv_labels == "segmenter" and segmenter is None and segmentations is None:
            raise ValueError("data.pv_labels=segmenter needs a segmenter or cached segmentations (MapDataset(...))")
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.frames)

    def set_epoch(self, epoch: int) -> None:
        """Reseeds the augmentation (call before iterating an epoch, as DistributedSampler.set_epoch)."""
        self.epoch = int(epoch)

    @property
    def tokens(self) -> tuple[str, ...]:
        return tuple(k.sample.token for k in self.frames)

    def target(self, index: int) -> tuple[VectorMap, np.ndarray | None, float]:
        """Target vectors, observed mask on the label grid (None: all observed) and coverage of a sample."""
        s = self.frames[index].sample
        if self.label_store is None:
            return s.map_ego, None, 1.0
        label = self.label_store.read(s.token)
        return label.vectors, label.mask, float(label.coverage)

    def elements(self, token: str, vectors: VectorMap) -> VectorMap:
        """A sample's element targets: its map vectors, followed by its centrelines when the set has them."""
        if self.centerlines is None:
            return vectors
        return VectorMap(vectors.elements + self.centerlines[token].elements)

    def ground_truth(self) -> dict[str, VectorMap]:
        """Token -> the world's GT elements of every sample (map, + centrelines), for evaluation."""
        return {k.sample.token: self.elements(k.sample.token, k.sample.map_ego) for k in self.frames}

    def _rng(self, index: int) -> np.random.Generator | None:
        if not (self.train and self.cfg.augment.enabled):
            return None
        return np.random.default_rng([self.seed, self.epoch, index])

    def _road_labels(self, kf: Keyframe, cam: str, rgb: np.ndarray) -> np.ndarray:
        if self.cfg.pv_labels == "segmenter" and self.segmentations is not None:
            if kf.sample.trip not in self.segmentations:
                raise DataError(f"sample {kf.sample.token}: no cached segmentations of trip {kf.sample.trip}")
            return read_segmentation(self.segmentations[kf.sample.trip], kf.sample.token, cam)
        ref = kf.labels.get(cam)
        if ref is None:
            raise DataError(f"sample {kf.sample.token}: camera {cam} has no label image (data.pv_targets=labels)")
        fine = read_image(self.root / ref, rgb=False)
        if self.cfg.pv_labels == "segmenter":
            depth = read_depth(self.root / kf.depths[cam]) if cam in kf.depths else None
            key = segment_key(kf.sample.token, cam)
            request = SegmentRequest(rgb=rgb, key=key, true_label=fine, depth=depth, night=kf.night)
            fine = self.segmenter.segment(request)
        return remap_to_road(fine)

    def photometric_draws(self, index: int) -> list[aug.Photometric] | None:
        """The photometric augmentation __getitem__ draws for each camera of a sample this epoch (None:
        none), for a static geometry (data.augment.resize_jitter 0): the device data path's input."""
        rng = self._rng(index)
        if rng is None:
            return None
        if self.cfg.augment.resize_jitter > 0:
            raise ValueError("photometric_draws: the geometric augmentation draws first (data.augment.resize_jitter > 0)")
        return [aug.draw_photometric(self.cfg.augment, rng) for _ in self.frames[index].sample.cameras]

    def __getitem__(self, index: int) -> dict[str, np.ndarray | str]:
        return self.item(index, self._rng(index))

    def item(self, index: int, rng: np.random.Generator | None) -> dict[str, np.ndarray | str]:
        """Sample `index` augmented by draws from rng (None: not augmented)."""
        kf = self.frames[index]
        s, cfg, spec = kf.sample, self.cfg, self.spec
        vectors, mask, coverage = self.target(index)
        lidar = read_lidar(self.root / s.lidar, kf.lidar_to_ego) if (cfg.depth_targets and s.lidar) else None
        images, augs, pv, pv_valid, depth = [], [], [], [], []
        for cam in s.cameras:
            ref = s.images[cam.name]
            rgb = read_image(self.root / ref, rgb=True)
            if rgb.shape[:2] != (cam.height, cam.width):
                got, want = f"{rgb.shape[1]}x{rgb.shape[0]}", f"{cam.width}x{cam.height}"
                raise DataError(f"{self.root / ref}: image is {got}, camera {cam.name} says {want}")
            img_aug, size = aug.geometric_aug(cam.width, cam.height, cfg.image_scale, cfg.augment, rng)
            image = aug.warp_image(rgb, img_aug, size)
            if rng is not None:
                image = aug.photometric(image, cfg.augment, rng)
            hw = (size[1], size[0])
            feat_hw = spec.feature_shape(hw)
            if cfg.pv_targets == "labels":
                road = aug.warp_labels(self._road_labels(kf, cam.name, rgb), img_aug, size, fill=int(RoadClass.MASK))
                t, v = pv_targets_from_labels(road, feat_hw, spec.feature_stride)
            elif cfg.pv_targets == "projected":
                t, v = pv_targets_projected(
                    vectors, cam.intrinsics, cam.cam_to_ego, img_aug, hw, feat_hw, spec.feature_stride, cfg.pv_densify_m
                )
            else:
                t, v = np.zeros((NUM_CLASSES, *feat_hw), np.float32), np.zeros(feat_hw, bool)
            if lidar is not None:
                d = depth_targets(
                    lidar, cam.intrinsics, cam.cam_to_ego, img_aug, hw, feat_hw, spec.feature_stride, spec.depth_bins
                )
            else:
                d = np.full(feat_hw, -1, np.int64)
            images.append(image), augs.append(img_aug), pv.append(t), pv_valid.append(v), depth.append(d)
        classes, points = element_targets(self.elements(s.token, vectors), spec.num_points)
        grid = spec.bev_grid
        return {
            "token": s.token,
            "images": np.stack(images),
            "intrinsics": np.stack([c.intrinsics for c in s.cameras]).astype(np.float32),
            "cam_to_ego": np.stack([c.cam_to_ego for c in s.cameras]).astype(np.float32),
            "img_aug": np.stack(augs).astype(np.float32),
            "label_classes": classes,
            "label_points": points,
            "bev_seg": rasterize_bev_seg(vectors, grid, cfg.bev_seg_width_m),
            "bev_seg_valid": np.ones(grid.shape, bool) if mask is None else resample_mask(mask, grid.shape),
            "bev_mask": np.ones(spec.mask_shape, bool) if mask is None else resample_mask(mask, spec.mask_shape),
            "pv_seg": np.stack(pv),
            "pv_valid": np.stack(pv_valid),
            "depth": np.stack(depth),
            "coverage": np.float32(coverage),
        }


def _check_unlabelled(tokens: Sequence[str], labels: LabelStore, max_fraction: float) -> tuple[str, ...]:
    """The tokens without a label in the store: logged, and a DataError when more than max_fraction of them."""
    missing = tuple(t for t in tokens if t not in labels)
    if not missing:
        return missing
    fraction = len(missing) / len(tokens)
    what = (f"{len(missing)} of {len(tokens)} keyframes ({fraction:.1%}) have no label in {labels.root}, "
            f"e.g. {list(missing[:3])}")
    if fraction > max_fraction:
        raise DataError(f"{what}: more than data.max_unlabelled={max_fraction:g} of them (a store made for other "
                        "splits, groups or data?); raise data.max_unlabelled to train on the labelled ones")
    log.warning("%s: left out (data.max_unlabelled=%g)", what, max_fraction)
    return missing


def _check_centerlines(cfg: DataConfig, spec: TargetSpec, centerlines) -> Mapping[str, VectorMap] | None:
    with_centerlines = len(ELEMENT_CLASS_NAMES)
    if cfg.centerlines != (spec.num_classes == with_centerlines):
        raise ValueError(
            f"data.centerlines={cfg.centerlines} needs model.num_classes="
            f"{with_centerlines if cfg.centerlines else NUM_CLASSES}, got {spec.num_classes}"
        )
    if cfg.centerlines and centerlines is None:
        raise ValueError("data.centerlines needs centreline targets: MapDataset(centerlines=centerline_targets(...))")
    return centerlines if cfg.centerlines else None


def centerline_targets(store: WorldStore, cfg: DataConfig, split: str | None) -> dict[str, VectorMap] | None:
    """Token -> CENTERLINE_CLASS targets of a split's keyframes when cfg.centerlines (None when off).

    targets=gt: the world's lane centrelines, path-wise as MapTRv2 (mapping.labels.centerline);
    targets=pseudo: the labels of cfg.centerline_store for the keyframes it holds.
    """
    from mapping.labels.centerline import gt_centerlines  # noqa: PLC0415 (only runs with centrelines)

    if not cfg.centerlines:
        return None
    if cfg.targets == "gt":
        return gt_centerlines(store, split)
    labels = LabelStore.open(cfg.centerline_store)
    labels.check_data(store.provenance, "data.centerline_store")
    tokens = [f.token for trip in store.trips(split) for f in trip.keyframes if f.token in labels]
    return {t: labels.read(t).vectors for t in tokens}


def segment_key(token: str, camera: str) -> str:
    """The key that seeds the synthetic segmenter for one image (the same in label generation)."""
    return f"{token}/{camera}"
