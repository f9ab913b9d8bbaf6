"""Assemble a training run from typed configs: process group, device, data, model, assigner, Trainer.

`build_trainer` is what scripts/train.py calls after composing the Hydra config; tests
call it directly. The validation set always scores against the world's GT map; when the
label store also covers the validation samples, their masks enable the observed-area AP.

Pseudo-labels (data.targets=pseudo) come from data.label_store: a finished store folder,
or "auto": the store mapping.labels.pipeline makes from the run's recon / segmenter / post
configs (single- or multi-trip by recon.multi_trip; every stage cached under data_root),
built on the run's device unless complete. Under DDP each rank labels its share of the
reconstruction groups (shard = rank) and then waits by polling the store's files, not in
a collective, so label generation may outlast the process group's timeout; ranks must
share data_root (one file system).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from pathlib import Path

import torch

from mapping.data.io import DataError
from mapping.data.source import DataStore
from mapping.data.store import WorldStore
from mapping.geometry import BevMask
from engine.recon.config import ReconConfig
from mapping.labels.pipeline import LabelsConfig, label_store_location, make_pseudolabels, open_label_store
from mapping.labels.post import PostConfig
from mapping.labels.segment_cache import segment_trip
from mapping.labels.store import LabelStore
from mapping.model.config import ModelConfig
from mapping.model.model import MapModel
from mapping.semantics.factory import make_segmenter
from mapping.semantics.segmenters import SegmenterConfig
from mapping.train import ddp
from mapping.train.assign import AssignConfig
from mapping.train.config import LABEL_STORE_AUTO, DataConfig, TrainConfig
from mapping.train.dataset import MapDataset, TargetSpec, centerline_targets, keyframes
from mapping.train.assign.matching import make_assigner
from mapping.train.rundir import RunLock
from mapping.train.subset import gt_subset
from mapping.train.trainer import Trainer

log = logging.getLogger("mapping.train")


def validation_masks(store: LabelStore, tokens: tuple[str, ...]) -> dict[str, BevMask] | None:
    """Observed masks of the validation samples the label store covers (None unless it covers all)."""
    if not tokens or not all(t in store for t in tokens):
        return None
    return {t: BevMask(store.read(t).mask, store.grid) for t in tokens}


def eval_dataset(store: DataStore, data: DataConfig, spec: TargetSpec, split: str) -> MapDataset | None:
    """The keyframes of a split as model inputs with GT targets and no auxiliary ones (None: no keyframes)."""
    frames = keyframes(store, split)
    if not frames:
        return None
    cfg = dataclasses.replace(data, targets="gt", label_store=None, pv_targets="none", depth_targets=False)
    return MapDataset(store.root, frames, cfg, spec, train=False, centerlines=centerline_targets(store, cfg, split))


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


def pseudo_label_store(
    store: WorldStore,
    data: DataConfig,
    recon_cfg: ReconConfig | None,
    segmenter_cfg: SegmenterConfig | None,
    post_cfg: PostConfig | None,
    data_root,
    ctx: ddp.DistContext = ddp.DistContext(),
    device: str | torch.device = "cpu",
    poll_s: float = 10.0,
    sleep: Callable[[float], None] = time.sleep,
) -> LabelStore:
    """The label store data.label_store names: a finished folder, or (auto) the pipeline's, built if missing.

    Ranks label their shard of the groups, then call `sleep(poll_s)` until the other shards are done.
    """
    if data.label_store != LABEL_STORE_AUTO:
        try:
            labels = LabelStore.open(data.label_store)
            labels.check_data(store.provenance, "data.label_store")  # a store of another world or dataset
            return labels
        except DataError as e:
            hint = f"set data.label_store={LABEL_STORE_AUTO} to build the pseudo-labels with mapping.labels.pipeline"
            raise DataError(f"data.label_store={data.label_store!r}: {e}; {hint}") from e
    given = {"recon": recon_cfg, "segmenter": segmenter_cfg, "post": post_cfg, "data_root": data_root}
    missing = [name for name, value in given.items() if value is None]
    if missing:
        raise ValueError(f"data.label_store={LABEL_STORE_AUTO} builds the labels with mapping.labels.pipeline and "
                         f"needs the {' / '.join(missing)} config(s), got None")
    if data.train_split not in recon_cfg.splits:
        raise ValueError(f"data.label_store={LABEL_STORE_AUTO}: recon.splits {list(recon_cfg.splits)} must include "
                         f"data.train_split {data.train_split!r}")
    root, provenance = label_store_location(store, recon_cfg, segmenter_cfg, post_cfg, data_root)
    mode = "multi-trip" if recon_cfg.multi_trip else "single-trip"
    if (root / "index.json").is_file():
        if ctx.is_main:
            log.info("pseudo-labels (%s): reusing the complete store %s", mode, root)
        return open_label_store(root, provenance)
    if ctx.is_main:
        log.info("pseudo-labels (%s): building %s on %s (%d process(es) share the groups)", mode, root, device,
                 ctx.world_size)
    t0 = time.perf_counter()
    shard = LabelsConfig(shard=ctx.rank, num_shards=ctx.world_size)

    def attempt() -> LabelStore | None:  # labels this rank's unfinished groups; the store once every group is done
        return make_pseudolabels(store, recon_cfg, segmenter_cfg, post_cfg, data_root, shard, device=str(device),
                                 progress=ctx.is_main)

    labels = attempt()
    while labels is None:  # other ranks' groups still running
        sleep(poll_s)
        labels = attempt()
    if ctx.is_main:
        log.info("pseudo-labels (%s): built %d keyframes in %.0f s: %s", mode, len(labels.tokens),
                 time.perf_counter() - t0, root)
    return labels


def build_trainer(
    world_dir: str | Path | DataStore,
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
    post_cfg: PostConfig | None = None,
) -> Trainer:
    """Everything a run needs, on this process's device and shard.

    world_dir: a synthetic world folder, or an opened DataStore (mapping.data.source: a
    WorldStore or a NuScenesStore). With data.pv_labels=segmenter, recon_cfg and data_root, the PV targets are the cached
    road-class segmentations the label pipeline uses (mapping.labels.segment_cache; rank 0
    fills the cache first); without them the segmenter runs on the fly (plain remap).
    data.label_store=auto needs segmenter_cfg, recon_cfg, post_cfg and data_root
    (pseudo_label_store); the resolved store folder goes into config["resolved"].
    """
    requested = "cuda" if device == "auto" and torch.cuda.is_available() else device
    ctx = ddp.init_from_env("cuda" if requested.startswith("cuda") else "cpu")
    if train.log_dir and ctx.is_main:
        RunLock.check(train.log_dir)  # a folder in use fails here, before labels are built; the Trainer takes it
    dev = ddp.device_for(ctx, device)
    if dev.type == "cuda":
        torch.backends.cudnn.benchmark = True
    torch.manual_seed(seed)  # same init everywhere (DDP broadcasts rank 0's anyway)
    store = WorldStore.open(world_dir) if isinstance(world_dir, (str, Path)) else world_dir  # or an opened DataStore
    labels = None
    if data.targets == "pseudo":
        labels = pseudo_label_store(store, data, recon_cfg, segmenter_cfg, post_cfg, data_root, ctx, dev)
        if config is not None:
            config = {**config, "resolved": {"label_store": str(labels.root)}}
    segmentations = None
    from_cache = data.pv_targets == "labels" and data.pv_labels == "segmenter"
    if from_cache and segmenter_cfg is not None and recon_cfg is not None and data_root is not None:
        segmentations = cached_segmentations(store, data.train_split, segmenter_cfg, recon_cfg, data_root, ctx)
    model = MapModel(model_cfg)
    spec = TargetSpec.of(model)
    segmenter = make_segmenter(segmenter_cfg) if segmenter_cfg is not None else None
    train_frames = keyframes(store, data.train_split)
    if data.gt_fraction < 1.0:  # semi-supervised fine-tuning / its GT-only twin: whole trips (mapping.train.subset)
        train_frames, subset = gt_subset(train_frames, data.gt_fraction, data.subset_seed)
        if ctx.is_main:
            log.info("GT subset (data.gt_fraction %g, seed %d): %s", data.gt_fraction, data.subset_seed, subset.describe())
    train_set = MapDataset(
        store.root, train_frames, data, spec,
        label_store=labels, segmenter=segmenter, segmentations=segmentations, seed=seed,
        centerlines=centerline_targets(store, data, data.train_split),
    )  # fmt: skip
    val_set = eval_dataset(store, data, spec, data.val_split)
    masks, val_labels = None, None
    if val_set is not None:
        masks = validation_masks(labels, val_set.tokens) if labels is not None else None
        val_labels = {t: labels.read(t).vectors for t in masks} if masks else None  # for the figures
    if ctx.is_main:
        log.info(
            "train %s: %d samples (%s targets%s), val %d samples, device %s x %d",
            train.name, len(train_set), data.targets,
            f", coverage >= {data.min_coverage}" if labels is not None else "",
            len(val_set) if val_set is not None else 0, dev, ctx.world_size,
        )  # fmt: skip
    return Trainer(
        model, train_set, train, make_assigner(assign_cfg, dev),
        device=dev, val_set=val_set, val_masks=masks, val_labels=val_labels, ctx=ctx, seed=seed, config=config,
        val_gt=val_set.ground_truth() if data.centerlines and val_set is not None else None,
    )  # fmt: skip
