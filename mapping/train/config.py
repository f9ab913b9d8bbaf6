"""Typed schemas of the Hydra groups `data` (what the model trains on) and `train` (how).

Defaults follow MapTRv2 / the reference implementation (REFERENCE.md): AdamW 6e-4 with
weight decay 0.01, backbone LR x 0.1, cosine schedule with a 500-iteration linear
warm-up from 1/3 of the LR, gradient clipping at 35, fp16 autocast on CUDA, 24 epochs;
losses focal 2, point L1 1, direction 0.005, BEV seg BCE (pos_weight 4), PV seg BCE 2,
depth CE 3. Units: metres, pixels of the input image, iterations = optimiser steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Union

from mapping.conventions import DICE_LOSS_SHAPE


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _tuple(obj: object, name: str) -> None:
    value = getattr(obj, name)
    if isinstance(value, list):
        object.__setattr__(obj, name, tuple(value))


TARGETS = ("gt", "pseudo")
PV_TARGETS = ("projected", "labels", "none")  # MapTRv2's projected map / segmentation images / off
PV_LABELS = ("renderer", "segmenter")  # label images behind pv_targets=labels: true labels / segmenter output
DIRECTION_MODES = ("target", "self")  # MapTR's cosine to the target's edges / MapVR's self-supervised one
# data.label_store value: the store mapping.labels.pipeline builds (or has built) from the run's recon / segmenter /
# post configs, single- or multi-trip by recon.multi_trip (mapping.train.run.pseudo_label_store)
LABEL_STORE_AUTO = "auto"
RESUME_FORCE = "force"  # train.resume value: resume even under a changed config
DATA_PATHS = ("auto", "loader", "device")
COMPILE_MODES = ("off", "default", "reduce-overhead", "max-autotune-no-cudagraphs")  # train.compile


@dataclass(frozen=True)
class AugmentConfig:
    """Training-time image augmentation (MapTR: photometric distortion + fixed rescale)."""

    enabled: bool = True
    resize_jitter: float = 0.0  # scale drawn in [1 - r, 1 + r] x data.image_scale, then crop/pad (BEVDet)
    photometric_prob: float = 0.5  # chance of each photometric step (mmdet PhotoMetricDistortion)
    brightness_delta: float = 32.0  # added to 0..255 intensities, uniform in [-d, d]
    contrast_range: tuple[float, float] = (0.5, 1.5)
    saturation_range: tuple[float, float] = (0.5, 1.5)
    hue_delta: float = 18.0  # degrees

    def __post_init__(self) -> None:
        for name in ("contrast_range", "saturation_range"):
            _tuple(self, name)
            lo, hi = getattr(self, name)
            _check(0 < lo <= hi, f"data.augment.{name} must be (lo, hi) with 0 < lo <= hi, got {getattr(self, name)}")
        p = "data.augment"
        _check(0.0 <= self.resize_jitter < 1.0, f"{p}.resize_jitter must be in [0, 1), got {self.resize_jitter}")
        prob = self.photometric_prob
        _check(0.0 <= prob <= 1.0, f"{p}.photometric_prob must be in [0, 1], got {prob}")
        _check(self.brightness_delta >= 0 and self.hue_delta >= 0, f"{p}.brightness_delta / hue_delta must be >= 0")


@dataclass(frozen=True)
class DataConfig:
    """Schema of the Hydra group `data`: samples, targets and their filters."""

    targets: str = "gt"  # gt: the world's GT map; pseudo: a label store
    label_store: Optional[str] = None  # pseudo-label store folder (mapping.labels.store), or "auto" (LABEL_STORE_AUTO)
    min_coverage: float = 0.0  # tau_m: pseudo samples with less BEV coverage are dropped
    # fraction of the split's keyframes that may have no pseudo-label (counted and logged; more: an error)
    max_unlabelled: float = 0.0
    train_split: str = "train"
    val_split: str = "val"
    max_samples: int = 0  # > 0: only the first N training samples (demos, smoke tests)
    gt_fraction: float = 1.0  # < 1: train on the GT of these whole training trips only (mapping.train.subset)
    subset_seed: int = 0  # order in which trips enter the subset; subsets of one seed are nested
    image_scale: float = 1.0  # stored images -> model input (MapTR: 0.5 of nuScenes' 1600 x 900)
    pv_targets: str = "projected"
    pv_labels: str = "renderer"  # with pv_targets=labels: the renderer's true labels or the segmenter's output
    pv_densify_m: float = 0.2  # projected targets: map elements resampled to this spacing before projection
    bev_seg_width_m: float = 0.6  # line width of the BEV seg targets (at least one BEV cell)
    depth_targets: bool = True  # LiDAR projected into the images (off: no depth loss)
    num_workers: int = 0
    # a fourth class, lane centrelines (needs model.num_classes=4): the world's, path-wise (targets=gt), or
    # centerline_store's (targets=pseudo; scripts/make_centerlines.py); validation always scores the world's
    centerlines: bool = False
    centerline_store: Optional[str] = None  # centreline label store folder (mapping.labels.centerline)
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def __post_init__(self) -> None:
        _check(self.targets in TARGETS, f"data.targets must be one of {TARGETS}, got {self.targets!r}")
        _check(
            self.targets != "pseudo" or bool(self.label_store),
            f"data.label_store must name a pseudo-label store folder or {LABEL_STORE_AUTO!r} when data.targets=pseudo",
        )
        _check(0.0 <= self.min_coverage <= 1.0, f"data.min_coverage must be in [0, 1], got {self.min_coverage}")
        _check(self.max_samples >= 0, f"data.max_samples must be >= 0, got {self.max_samples}")
        _check(0.0 <= self.max_unlabelled <= 1.0, f"data.max_unlabelled must be in [0, 1], got {self.max_unlabelled}")
        _check(0.0 < self.gt_fraction <= 1.0, f"data.gt_fraction must be in (0, 1], got {self.gt_fraction}")
        _check(
            self.gt_fraction == 1.0 or self.targets == "gt",
            f"data.gt_fraction < 1 selects GT trips and needs data.targets=gt, got {self.targets!r}",
        )
        _check(0 < self.image_scale <= 4, f"data.image_scale must be in (0, 4], got {self.image_scale}")
        _check(self.pv_targets in PV_TARGETS, f"data.pv_targets must be one of {PV_TARGETS}, got {self.pv_targets!r}")
        _check(self.pv_labels in PV_LABELS, f"data.pv_labels must be one of {PV_LABELS}, got {self.pv_labels!r}")
        _check(self.pv_densify_m > 0 and self.bev_seg_width_m > 0, "data.pv_densify_m / bev_seg_width_m must be > 0")
        _check(self.num_workers >= 0, f"data.num_workers must be >= 0, got {self.num_workers}")
        _check(
            not (self.centerlines and self.targets == "pseudo") or bool(self.centerline_store),
            "data.centerline_store must name a centreline label store folder when data.centerlines and targets=pseudo",
        )


@dataclass(frozen=True)
class LossConfig:
    """Weights and settings of the training losses (each decoder layer gets the map losses)."""

    cls_weight: float = 2.0  # sigmoid focal loss
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    pts_weight: float = 1.0  # L1 over the matched permutation, one-to-one matches only
    dir_weight: float = 0.005  # MapTR 0.005 (target); MapVR self-supervised: 0.002
    dir_mode: str = "target"
    dice_weight: float = 0.0  # MapVR rendered Dice (15 with MapVR losses); 0 = off
    dice_masked: bool = True  # Dice over observed cells of Batch.bev_mask only (mask-aware); False: every cell (naive)
    dice_shape: tuple[int, int] = DICE_LOSS_SHAPE  # (rows along x, cols along y)
    tau_line: float = 2.0  # squared pixels of dice_shape
    tau_polygon: float = 4.0
    bev_weight: float = 1.0
    bev_pos_weight: float = 4.0
    bev_masked: bool = False  # BEV seg only over observed cells (mask-aware training)
    pv_weight: float = 2.0  # MapTRv2 2; the reference's segmenter targets: 10
    pv_pos_weight: float = 1.0
    depth_weight: float = 3.0
    cls_exclude_masked: bool = False  # focal loss skips fully masked predictions not matched one-to-one

    def __post_init__(self) -> None:
        _tuple(self, "dice_shape")
        p = "train.loss"
        for name in ("cls_weight", "pts_weight", "dir_weight", "dice_weight", "bev_weight", "pv_weight"):
            _check(getattr(self, name) >= 0, f"{p}.{name} must be >= 0, got {getattr(self, name)}")
        _check(self.depth_weight >= 0, f"{p}.depth_weight must be >= 0, got {self.depth_weight}")
        modes = DIRECTION_MODES
        _check(self.dir_mode in modes, f"{p}.dir_mode must be one of {modes}, got {self.dir_mode!r}")
        shape = self.dice_shape
        _check(len(shape) == 2 and min(shape) >= 1, f"{p}.dice_shape must be (H, W), got {shape}")
        _check(self.tau_line > 0 and self.tau_polygon > 0, "train.loss.tau_line / tau_polygon must be > 0")
        _check(self.bev_pos_weight > 0 and self.pv_pos_weight > 0, "train.loss.*_pos_weight must be > 0")


@dataclass(frozen=True)
class TrainConfig:
    """Schema of the Hydra group `train`: optimisation, schedule, logging, checkpoints, evaluation."""

    name: str = "default"  # run name: the log folder's default name and the report's title
    log_dir: Optional[str] = None  # TensorBoard logs, checkpoints, report; None: no files (tests)
    epochs: int = 24
    batch_size: int = 4  # per process
    max_steps: int = 0  # > 0: stop after this many optimiser steps (smoke runs)
    lr: float = 6e-4
    weight_decay: float = 0.01
    backbone_lr_mult: float = 0.1
    warmup_iters: int = 500
    warmup_ratio: float = 1.0 / 3.0  # LR factor at step 0, linear to 1 at warmup_iters
    min_lr_ratio: float = 1e-3  # cosine floor, as a factor of lr
    grad_clip: float = 35.0  # max global L2 norm; 0 = off
    amp: bool = True  # fp16 autocast + grad scaling; only on CUDA
    log_every: int = 10  # steps between scalar logs
    eval_every: int = 0  # epochs between validation AP runs; 0: at the end only
    checkpoint_every: int = 1  # epochs between checkpoints (the last epoch always)
    # continue from log_dir/checkpoints/last.pt when it exists; its config must match this run's (keys outside
    # mapping.train.semisup.RESUME_NEUTRAL_KEYS), else an error; "force": resume under the changed config anyway;
    # false: start afresh (the folder's checkpoints are replaced)
    resume: Union[bool, str] = True
    init_from: Optional[str] = None  # model weights to start from (a checkpoint); fresh optimiser and schedule
    # a checkpoint whose optimiser steps are added to this run's schedule, as whole epochs (its weights
    # are not loaded): a GT-only control that trains as many steps as pre-training + fine-tuning
    extend_by_steps_of: Optional[str] = None
    eval_batch_size: int = 2
    eval_max_predictions: int = 50  # MapTR's top-k over query x class scores
    # validation samples drawn (predictions over GT and the observed mask) to TensorBoard at each evaluation
    eval_figures: int = 3
    progress: bool = True  # progress bars with ETA on an interactive terminal (never in logs / pipes)
    # where batches come from (mapping.train.device_data): loader (DataLoader workers decode and augment on
    # the host), device (the training set kept on the device, augmented there), auto: device on CUDA when the
    # set fits in device_data_gb and its augmentation allows it, else loader
    data_path: str = "auto"
    device_data_gb: float = 8.0
    cuda_graphs: bool = False  # the model's forward + backward replayed from CUDA graphs (mapping.train.accelerate)
    compile: str = "off"  # torch.compile mode of the model: off | default | reduce-overhead | max-autotune-no-cudagraphs
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        positive = ("epochs", "batch_size", "eval_batch_size", "eval_max_predictions", "log_every", "checkpoint_every")
        for name in positive:
            _check(getattr(self, name) >= 1, f"train.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("max_steps", "warmup_iters", "eval_every", "eval_figures"):
            _check(getattr(self, name) >= 0, f"train.{name} must be >= 0, got {getattr(self, name)}")
        _check(self.lr > 0, f"train.lr must be > 0, got {self.lr}")
        _check(self.weight_decay >= 0, f"train.weight_decay must be >= 0, got {self.weight_decay}")
        _check(self.backbone_lr_mult >= 0, f"train.backbone_lr_mult must be >= 0, got {self.backbone_lr_mult}")
        _check(0 < self.warmup_ratio <= 1, f"train.warmup_ratio must be in (0, 1], got {self.warmup_ratio}")
        _check(0 <= self.min_lr_ratio <= 1, f"train.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")
        _check(self.grad_clip >= 0, f"train.grad_clip must be >= 0, got {self.grad_clip}")
        resume = self.resume
        if isinstance(resume, str):
            resume = {"true": True, "false": False}.get(resume.strip().lower(), resume.strip().lower())
        ok = isinstance(resume, bool) or resume == RESUME_FORCE
        _check(ok, f"train.resume must be true, false or {RESUME_FORCE!r}, got {self.resume!r}")
        object.__setattr__(self, "resume", resume)
        _check(self.data_path in DATA_PATHS, f"train.data_path must be one of {DATA_PATHS}, got {self.data_path!r}")
        _check(self.device_data_gb > 0, f"train.device_data_gb must be > 0, got {self.device_data_gb}")
        _check(self.compile in COMPILE_MODES, f"train.compile must be one of {COMPILE_MODES}, got {self.compile!r}")
