"""Pseudo-label generation: world -> segmentation -> surfel reconstruction -> BEV -> post-processing -> label store.

Every stage caches its artifact under the data root, keyed by the configs that made it:
the simulated world (mapping.data.simulate), segmentations and reconstructions
(mapping.labels.segment_cache / reconstruct), and the label store here::

    <data_root>/labels/<world folder>/<single_trip|multi_trip>-<hash>/
        groups/<group>.json       one per reconstruction group, written when its labels are
                                  (mapping.labels.records.GroupMarker: coverage and post-processing
                                  times per keyframe, the group's reconstruction folder and stats)
        <token>.npz               per keyframe (mapping.labels.store)
        index.json                written last, when every group is done

<hash> covers the reconstruction folder, the BEV render settings (recon.bev_*), the
planned groups (so recon.splits, multi_trip, group_distance and max_trips) and the post
config: a store holds exactly the keyframes of its groups.

Work is sharded over reconstruction groups (single trips, or multi-trip groups):
shard k of n takes groups k, k + n, ... . Several processes (a Hydra multirun over
labels.shard with the joblib launcher, or Slurm/Ray launchers) fill one store; the run that
finds every group done writes the index. A rerun skips finished groups, so an interrupted
generation resumes where it stopped.

Within a process (LabelsConfig): `concurrent_groups` reconstructions are optimised together
(mapping.labels.reconstruct.reconstruct_groups), `io_workers` threads write the BEV files, and
`post_workers` processes post-process finished groups while the next ones reconstruct (each
worker reads a group's stored BEVs and writes its labels; the marker is written here when
all are done). The defaults (1, 0, 0) run every stage in turn in this process.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import multiprocessing
from dataclasses import dataclass
from pathlib import Path

from engine.recon.config import ReconConfig
from mapping.data.io import atomic_write_json, config_hash, read_json
from mapping.data.provenance import Provenance, check
from mapping.data.store import WorldStore
from mapping.labels.post import PostConfig
from mapping.labels.post_jobs import PostJob, post_group
from mapping.labels.reconstruct import (
    ReconGroup, bev_grid, plan_groups, recon_root, reconstruct_groups, render_settings,
)  # fmt: skip
from mapping.labels.records import (
    GroupMarker, GroupResult, GroupTiming, KeyframeEval, LabelEval, LabelTimings, SplitAp, Spread,
)  # fmt: skip
from mapping.labels.store import LabelStore, write_index
from mapping.semantics.segmenters import SegmenterConfig


@dataclass(frozen=True)
class LabelsConfig:
    """Hydra group `labels`: which shard of the groups this process labels, and how it overlaps its stages."""

    shard: int = 0
    num_shards: int = 1
    concurrent_groups: int = 1  # reconstructions optimised together (GPU: small views share the device)
    post_workers: int = 0  # processes post-processing finished groups meanwhile (0: in this process, in turn)
    io_workers: int = 0  # threads writing BEV files (0: in this thread)

    def __post_init__(self) -> None:
        if self.num_shards < 1:
            raise ValueError(f"labels.num_shards: must be >= 1, got {self.num_shards}")
        if not 0 <= self.shard < self.num_shards:
            raise ValueError(f"labels.shard: must be in [0, {self.num_shards}), got {self.shard}")
        for name, least in (("concurrent_groups", 1), ("post_workers", 0), ("io_workers", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                raise ValueError(f"labels.{name}: must be an int >= {least}, got {v!r}")


def _label_store_key(store: WorldStore, recon_cfg: ReconConfig, seg_cfg: SegmenterConfig, post_cfg: PostConfig,
                     data_root) -> dict:
    recon = recon_root(store, recon_cfg, seg_cfg, data_root).name
    grid, pad_px = bev_grid(recon_cfg)
    return {"recon": recon, "render": render_settings(recon_cfg, grid, pad_px).to_json(),
            "groups": sorted(g.name for g in plan_groups(store, recon_cfg)), "post": dataclasses.asdict(post_cfg)}


def label_store_location(store: WorldStore, recon_cfg: ReconConfig, seg_cfg: SegmenterConfig, post_cfg: PostConfig,
                         data_root) -> tuple[Path, Provenance]:
    """Folder of the label store these configs make for this world, and what it is built from (its index.json
    records it; reusing the store checks it)."""
    key = _label_store_key(store, recon_cfg, seg_cfg, post_cfg, data_root)
    mode = "multi_trip" if recon_cfg.multi_trip else "single_trip"
    root = Path(data_root) / "labels" / store.name / f"{mode}-{config_hash(key)}"
    return root, store.provenance.derived("labels", **key)


def label_store_root(store: WorldStore, recon_cfg: ReconConfig, seg_cfg: SegmenterConfig, post_cfg: PostConfig,
                     data_root) -> Path:
    """Folder of the label store these configs make for this world."""
    return label_store_location(store, recon_cfg, seg_cfg, post_cfg, data_root)[0]


def open_label_store(root: Path, expected: Provenance) -> LabelStore:
    """The complete store in root, which must have been built from `expected` (when it records what from)."""
    labels = LabelStore.open(root)
    if labels.provenance is not None:
        check(labels.provenance, expected, f"label store {root}")
    return labels


def _post_job(root: Path, result: GroupResult, recon_cfg: ReconConfig, post_cfg: PostConfig) -> PostJob:
    grid, pad_px = bev_grid(recon_cfg)
    files = tuple((t, result.bev_path(t)) for t in sorted(result.keyframes))
    return PostJob(root, files, post_cfg, grid, pad_px)


def _marker(group: ReconGroup, result: GroupResult, post: tuple[dict, dict, dict]) -> GroupMarker:
    coverage, seconds, cpu = post
    return GroupMarker(group.name, tuple(group.trips), coverage, seconds, cpu, str(result.root), result.render.name,
                       result.field.stats, result.render.stats)


def _post_pool(workers: int) -> cf.Executor | None:
    if workers == 0:
        return None
    # spawn: the workers do not inherit this process's CUDA context or warp state
    return cf.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))


def make_pseudolabels(store: WorldStore, recon_cfg: ReconConfig, seg_cfg: SegmenterConfig, post_cfg: PostConfig,
                      data_root, labels: LabelsConfig = LabelsConfig(), device: str = "cpu",
                      progress: bool = True) -> LabelStore | None:
    """Label this shard's groups; return the complete store, or None while other shards are unfinished."""
    root, provenance = label_store_location(store, recon_cfg, seg_cfg, post_cfg, data_root)
    if (root / "index.json").is_file():
        return open_label_store(root, provenance)
    groups = plan_groups(store, recon_cfg)
    if not groups:
        raise ValueError(f"recon.splits {recon_cfg.splits}: no trips to label in {store.root}")
    todo = [g for g in groups[labels.shard :: labels.num_shards] if not (root / "groups" / f"{g.name}.json").is_file()]
    by_name = {g.name: g for g in todo}
    pool = _post_pool(labels.post_workers)
    pending: list[tuple[ReconGroup, GroupResult, cf.Future]] = []

    def write_marker(group, result, post) -> None:
        atomic_write_json(root / "groups" / f"{group.name}.json", _marker(group, result, post).to_json())

    try:
        for result in reconstruct_groups(store, todo, recon_cfg, seg_cfg, data_root, device, progress,
                                         concurrent=labels.concurrent_groups, io_workers=labels.io_workers):
            group = by_name[result.group]
            job = _post_job(root, result, recon_cfg, post_cfg)
            if pool is None:
                write_marker(group, result, post_group(job))
                continue
            pending.append((group, result, pool.submit(post_group, job)))
            for item in [p for p in pending if p[2].done()]:  # markers of groups finished meanwhile
                pending.remove(item)
                write_marker(item[0], item[1], item[2].result())
        for group, result, fut in pending:
            write_marker(group, result, fut.result())
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    markers = [root / "groups" / f"{g.name}.json" for g in groups]
    if not all(m.is_file() for m in markers):
        return None
    coverage: dict[str, float] = {}
    for m in markers:
        coverage.update(read_json(m)["coverage"])
    write_index(root, root.name.rsplit("-", 1)[-1], coverage, bev_grid(recon_cfg)[0], provenance)
    return LabelStore.open(root)


def group_markers(labels: LabelStore) -> list[GroupMarker]:
    """The groups/<group>.json markers of a complete store (coverage, post-processing times, recon stats), by name."""
    return [GroupMarker.from_json(read_json(p), str(p)) for p in sorted((Path(labels.root) / "groups").glob("*.json"))]


def evaluate_label_store(labels: LabelStore, store: WorldStore, split: str | None = None) -> dict:
    """Pseudo-labels scored as predictions (score 1) against the GT: full range and observed area only.

    Returns {"full": ChamferApResult, "observed": ChamferApResult, "coverage": {token: m}} over the
    keyframes the store labels (the paper's Tab. 1 and Fig. 5), or those of one split.
    """
    from mapping.eval.chamfer_ap import ScoredElement, evaluate_chamfer_ap  # noqa: PLC0415
    from mapping.geometry import BevMask  # noqa: PLC0415

    labels.check_data(store.provenance)
    gt = {s.token: s.map_ego for s in store.samples(split) if s.token in labels.coverage}
    preds, masks = {}, {}
    for token in gt:
        label = labels.read(token)
        preds[token] = [ScoredElement(int(e.cls), e.points, 1.0) for e in label.vectors.elements]
        masks[token] = BevMask(label.mask, labels.grid)
    return {
        "full": evaluate_chamfer_ap(preds, gt),
        "observed": evaluate_chamfer_ap(preds, gt, masks=masks),
        "coverage": {t: labels.coverage[t] for t in gt},
    }


def label_eval(labels: LabelStore, store: WorldStore, overrides=(), wall_s: float | None = None) -> LabelEval:
    """The record of a run's label_eval.json: AP per split, per-keyframe coverage, stage times.

    wall_s: the run's own elapsed time, when the caller measured it (the stage times are those
    recorded when each stage ran, cached ones included).
    """
    from mapping.eval.chamfer_ap import markdown_table  # noqa: PLC0415

    splits = sorted({loc.split for loc in store.locations()})  # one samples() call per split, not per location
    split_of = {s.token: split for split in splits for s in store.samples(split)}
    markers = group_markers(labels)
    keyframes = {}
    for m in markers:
        cpu = m.post_cpu_seconds or {}
        for token, cov in m.coverage.items():
            keyframes[token] = KeyframeEval(split_of.get(token), m.group, cov, m.post_seconds.get(token),
                                            cpu.get(token))
    ap, tables = {}, []
    for split in sorted({k.split for k in keyframes.values()} - {None}) + ["all"]:
        ev = evaluate_label_store(labels, store, None if split == "all" else split)
        ap[split] = SplitAp(ev["full"].to_dict(), ev["observed"].to_dict(), Spread.of(ev["coverage"].values()))
        tables.append(f"{split}:\n" + markdown_table([ev["full"], ev["observed"]]))
    timings = LabelTimings({m.group: GroupTiming.of(m) for m in markers},
                           Spread.of(k.post_s for k in keyframes.values() if k.post_s is not None),
                           Spread.of(k.post_cpu_s for k in keyframes.values() if k.post_cpu_s is not None), wall_s)
    return LabelEval(str(labels.root), str(store.root), labels.root.name.rsplit("-", 1)[0], tuple(overrides),
                     labels.grid, ap, keyframes, timings, "\n\n".join(tables))
