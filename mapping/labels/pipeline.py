"""Pseudo-label generation: world -> segmentation -> surfel reconstruction -> BEV -> post-processing -> label store.

Every stage caches its artifact under the data root, keyed by the configs that made it:
the simulated world (mapping.data.simulate), segmentations and reconstructions
(mapping.labels.segment_cache / reconstruct), and the label store here::

    <data_root>/labels/<world folder>/<single_trip|multi_trip>-<hash>/
        groups/<group>.json       one per reconstruction group, written when its labels are
        <token>.npz               per keyframe (mapping.labels.store)
        index.json                written last, when every group is done

Work is sharded over reconstruction groups (single trips, or multi-trip groups):
shard k of n takes groups k, k + n, ... . Several processes (a Hydra multirun over
labels.shard with the joblib launcher, or Slurm/Ray launchers) fill one store; the run that
finds every group done writes the index. A rerun skips finished groups, so an interrupted
generation resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from engine.recon.config import ReconConfig
from mapping.data.io import atomic_write_json, config_hash, read_json
from mapping.data.store import WorldStore
from mapping.labels.post import PostConfig, postprocess
from mapping.labels.reconstruct import ReconGroup, plan_groups, recon_root, reconstruct_group
from mapping.labels.store import LabelStore, write_index, write_label
from mapping.semantics.segmenters import SegmenterConfig


@dataclass(frozen=True)
class LabelsConfig:
    """Hydra group `labels`: which shard of the groups this process labels."""

    shard: int = 0
    num_shards: int = 1

    def __post_init__(self) -> None:
        if self.num_shards < 1:
            raise ValueError(f"labels.num_shards: must be >= 1, got {self.num_shards}")
        if not 0 <= self.shard < self.num_shards:
            raise ValueError(f"labels.shard: must be in [0, {self.num_shards}), got {self.shard}")


def label_store_root(store: WorldStore, recon_cfg: ReconConfig, seg_cfg: SegmenterConfig, post_cfg: PostConfig,
                     data_root) -> Path:
    """Folder of the label store these configs make for this world."""
    mode = "multi_trip" if recon_cfg.multi_trip else "single_trip"
    recon = recon_root(store, recon_cfg, seg_cfg, data_root).name
    digest = config_hash({"recon": recon, "post": dataclasses.asdict(post_cfg)})
    return Path(data_root) / "labels" / store.root.name / f"{mode}-{digest}"


def _label_group(root: Path, store: WorldStore, group: ReconGroup, recon_cfg, seg_cfg, post_cfg, data_root,
                 device, progress) -> dict[str, float]:
    result = reconstruct_group(store, group, recon_cfg, seg_cfg, data_root, device=device, progress=progress)
    coverage = {}
    for token in sorted(result.index["keyframes"]):
        bev = result.bev(token)
        label = postprocess(bev["classes"], bev["observed"], post_cfg)
        write_label(root, token, label)
        coverage[token] = float(label.coverage)
    return coverage


def make_pseudolabels(store: WorldStore, recon_cfg: ReconConfig, seg_cfg: SegmenterConfig, post_cfg: PostConfig,
                      data_root, labels: LabelsConfig = LabelsConfig(), device: str = "cpu",
                      progress: bool = True) -> LabelStore | None:
    """Label this shard's groups; return the complete store, or None while other shards are unfinished."""
    root = label_store_root(store, recon_cfg, seg_cfg, post_cfg, data_root)
    if (root / "index.json").is_file():
        return LabelStore.open(root)
    groups = plan_groups(store, recon_cfg)
    if not groups:
        raise ValueError(f"recon.splits {recon_cfg.splits}: no trips to label in {store.root}")
    for group in groups[labels.shard :: labels.num_shards]:
        marker = root / "groups" / f"{group.name}.json"
        if marker.is_file():
            continue
        coverage = _label_group(root, store, group, recon_cfg, seg_cfg, post_cfg, data_root, device, progress)
        atomic_write_json(marker, {"group": group.name, "trips": list(group.trips), "coverage": coverage})
    markers = [root / "groups" / f"{g.name}.json" for g in groups]
    if not all(m.is_file() for m in markers):
        return None
    coverage: dict[str, float] = {}
    for m in markers:
        coverage.update(read_json(m)["coverage"])
    write_index(root, root.name.rsplit("-", 1)[-1], coverage)
    return LabelStore.open(root)


def evaluate_label_store(labels: LabelStore, store: WorldStore) -> dict:
    """Pseudo-labels scored as predictions (score 1) against the GT: full range and observed area only.

    Returns {"full": ChamferApResult, "observed": ChamferApResult, "coverage": {token: m}} over the
    keyframes the store labels (the paper's Tab. 1 and Fig. 5).
    """
    from mapping.eval.chamfer_ap import ScoredElement, evaluate_chamfer_ap  # noqa: PLC0415
    from mapping.geometry import BevMask  # noqa: PLC0415

    gt = {s.token: s.map_ego for s in store.samples() if s.token in labels.coverage}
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
