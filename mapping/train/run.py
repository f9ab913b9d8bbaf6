"""Assemble a training run from typed configs: process group, device, data, model, assigner, Trainer.

`build_trainer` is what scripts/train.py calls after composing the Hydra config; tests
call it directly. The validation set always scores against the world's GT map; when the
label store also covers the validation samples, their masks enable the observed-area AP.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import torch

from mapping.data.store import WorldStore
from mapping.geometry import BevMask
from engine.recon.config import ReconConfig
from mapping.labels.segment_cache import segment_trip
from mapping.labels.store import LabelStore
from mapping.model.config import ModelConfig
from mapping.model.model import MapModel
from mapping.semantics.segmenters import SegmenterConfig, make_segmenter
from mapping.train import ddp
from mapping.train.assign import AssignConfig
from mapping.train.config import DataConfig, TrainConfig
from mapping.train.dataset import MapDataset, TargetSpec, keyframes
from mapping.train.matching import make_assigner
from mapping.train.trainer import Trainer

log = logging.getLogger("mapping.train")


def validation_masks(store: LabelStore, tokens: tuple[str, ...]) -> dict[str, BevMask] | None:
    """Observed masks of the validation samples the label store covers (None unless it covers all)."""
    if not tokens or not all(t in store for t in tokens):
        return None
    return {t: BevMask(store.read(t).mask, store.grid) for t in tokens}


def cached_segmentations(
    store: WorldStore, split: str, seg_cfg: SegmenterConfig, recon_cfg: ReconConfig, data_root, ctx: ddp.DistContext
) -> dict[str, Path]:
    """Trip token -> its cached segmentation folder for every trip of the split (rank 0 computes, then the rest)."""
    trips = store.trips(split)
    if ctx.is_main:
        for trip in trips:
            segment_trip(store, trip, seg_cfg, recon_cfg, data_root)
    ddp.barrier(ctx)
    return {trip.token: segment_trip(store, trip, seg_cfg, recon_cfg, data_root) for trip in trips}


def build_trainer(
    world_dir: str | Path,
    data: DataConfig,
    train: TrainConfig,
    model_cfg: ModelConfig,
    assign_cfg: AssignConfig,
    segmenter_cfg: SegmenterConfig | None = None,
    *,
    device: str = "auto",
    seed: int = 0,
    config: dict | None = None,
    recon_cfg: ReconConfig | None = None,
    data_root: str | Path | None = None,
) -> Trainer:
    """Everything a run needs, on this process's device and shard.

    With data.pv_labels=segmenter, recon_cfg and data_root, the PV targets are the cached
    road-class segmentations the label pipeline uses (mapping.labels.segment_cache; rank 0
    fills the cache first); without them the segmenter runs on the fly (plain remap).
    """
    requested = "cuda" if device == "auto" and torch.cuda.is_available() else device
    ctx = ddp.init_from_env("cuda" if requested.startswith("cuda") else "cpu")
    dev = ddp.device_for(ctx, device)
    if dev.type == "cuda":
        torch.backends.cudnn.benchmark = True
    torch.manual_seed(seed)  # same init everywhere (DDP broadcasts rank 0's anyway)
    store = WorldStore.open(world_dir)
    segmentations = None
    from_cache = data.pv_targets == "labels" and data.pv_labels == "segmenter"
    if from_cache and segmenter_cfg is not None and recon_cfg is not None and data_root is not None:
        segmentations = cached_segmentations(store, data.train_split, segmenter_cfg, recon_cfg, data_root, ctx)
    labels = LabelStore.open(data.label_store) if data.targets == "pseudo" else None
    model = MapModel(model_cfg)
    spec = TargetSpec.of(model)
    segmenter = make_segmenter(segmenter_cfg) if segmenter_cfg is not None else None
    train_set = MapDataset(
        store.root, keyframes(store, data.train_split), data, spec,
        label_store=labels, segmenter=segmenter, segmentations=segmentations, seed=seed,
    )  # fmt: skip
    val_frames = keyframes(store, data.val_split)
    val_set, masks = None, None
    if val_frames:
        # validation needs model inputs only: GT targets, no auxiliary targets
        val_cfg = dataclasses.replace(data, targets="gt", label_store=None, pv_targets="none", depth_targets=False)
        val_set = MapDataset(store.root, val_frames, val_cfg, spec, train=False)
        masks = validation_masks(labels, val_set.tokens) if labels is not None else None
    if ctx.is_main:
        log.info(
            "train %s: %d samples (%s targets%s), val %d samples, device %s x %d",
            train.name, len(train_set), data.targets,
            f", coverage >= {data.min_coverage}" if labels is not None else "",
            len(val_set) if val_set is not None else 0, dev, ctx.world_size,
        )  # fmt: skip
    return Trainer(
        model, train_set, train, make_assigner(assign_cfg),
        device=dev, val_set=val_set, val_masks=masks, ctx=ctx, seed=seed, config=config,
    )  # fmt: skip
