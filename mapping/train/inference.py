"""A trained checkpoint over a split: predictions in the evaluator's and MapTR's formats, their AP, BEV figures.

scripts/predict.py is the entry point. The run's own config, saved in every Trainer checkpoint,
says which data (synthetic world or nuScenes), model and input settings to use; dotted
`key=value` overrides change it (e.g. data_root=/elsewhere, nuscenes.dataroot=..., or
data.val_split to score another split's keyframes). Pseudo-labels (and their observed masks)
come from a label store: "auto" is the one the run trained on (report config resolved.label_store,
or data.label_store when it names a folder), "none" skips them, anything else is a store folder.

Files written into PredictConfig.out_dir:
- predictions.json: {token: [{cls, points, score}]}, ego frame (mapping.eval.io), the evaluator's input;
- nuscmap_results.json: MapTR's results file (NuScenesMapDataset._format_bbox), points in each sample's
  MapTR map frame (mapping.labels.export_maptr.maptr_from_ego_pose);
- gt.json, and masks.npz when the label store covers every sample: the evaluator's other inputs,
  so `scripts/evaluate.py --pred predictions.json --gt gt.json [--masks masks.npz]` scores them again;
  each records the data it was made from (mapping.eval.io provenance: `<file>.provenance.json` beside
  the JSON files, an entry in masks.npz), which evaluate.py checks;
- eval.json / eval.md: Chamfer AP, full range (and observed area with masks);
- figures/<token>.png: GT | pseudo-label | prediction over the observed mask (mapping.viz.predictions),
  for `figures` samples spread over the split.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader

from mapping.configs import to_dataclass
from mapping.data.checkpoint import load_checkpoint
from mapping.data.io import DataError, atomic_write_json
from mapping.eval.chamfer_ap import ChamferApResult, markdown_table
from mapping.eval.io import save_ground_truth, save_masks, save_predictions, write_results
from mapping.geometry import BevMask
from mapping.labels.store import LabelStore
from mapping.model.config import ModelConfig
from mapping.model.model import MapModel
from mapping.train.config import DataConfig, TrainConfig
from mapping.train.dataset import TargetSpec, collate
from mapping.train.evaluation import evaluate, predict

log = logging.getLogger("mapping.train")
LABELS_AUTO, LABELS_NONE = "auto", "none"
_SAFE = re.compile(r"[^A-Za-z0-9_.\-]+")


@dataclass(frozen=True)
class PredictConfig:
    """What scripts/predict.py runs (its command-line options)."""

    checkpoint: str  # a Trainer checkpoint (checkpoints/last.pt or epoch_<k>.pt of a run)
    out_dir: str = ""  # "": <run folder>/predictions/<split>
    split: str = "val"
    figures: int = 6  # samples drawn, spread over the split; 0: none
    min_score: float = 0.4  # predictions drawn from this score (all are written and scored)
    labels: str = LABELS_AUTO  # auto | none | a label store folder
    device: str = "auto"
    batch_size: int = 0  # 0: the run's train.eval_batch_size
    max_predictions: int = 0  # 0: the run's train.eval_max_predictions
    overrides: tuple[str, ...] = ()  # dotted key=value changes of the run's config

    def __post_init__(self) -> None:
        if self.figures < 0 or self.batch_size < 0 or self.max_predictions < 0:
            raise ValueError("figures / batch_size / max_predictions must be >= 0")
        if not 0.0 <= self.min_score <= 1.0:
            raise ValueError(f"min_score must be in [0, 1], got {self.min_score}")


@dataclass(frozen=True)
class PredictOutputs:
    out_dir: Path
    num_samples: int
    results: tuple[ChamferApResult, ...]
    files: tuple[Path, ...]  # everything written, figures included

    def markdown(self) -> str:
        return markdown_table(list(self.results), per_threshold=True)


def read_checkpoint(path: str | Path) -> tuple[dict, dict]:
    """(model state_dict, run config) of a Trainer checkpoint, loaded weights-only (tensors and plain data)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"--checkpoint: no checkpoint file at {path}")
    ckpt = load_checkpoint(path, "--checkpoint")  # the one weights-only loader: errors name the file
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("model"), dict):
        raise DataError(f"{path}: not a training checkpoint (no 'model' state_dict)")
    config = ckpt.get("config")
    if not isinstance(config, dict) or "model" not in config or "data" not in config:
        raise DataError(f"{path}: the checkpoint holds no run config with 'model' and 'data' (a Trainer checkpoint "
                        "of scripts/train.py carries one)")
    return ckpt["model"], config


def run_config(config: dict, overrides: tuple[str, ...] = ()) -> DictConfig:
    """The run's config with dotted key=value overrides applied."""
    cfg = OmegaConf.create(config)
    bad = [o for o in overrides if "=" not in o]
    if bad:
        raise ValueError(f"overrides must be key=value, got {bad}")
    return OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides))) if overrides else cfg


def open_store(cfg: DictConfig, device: str):
    """The run's data (scripts/train.py's source choice): the synthetic world or the nuScenes dataset."""
    from mapping.data.nuscenes.adapter import NuScenesConfig  # noqa: PLC0415
    from mapping.data.source import SourceConfig, open_source  # noqa: PLC0415 (heavy: warp, simulator)
    from mapping.data.synthetic.config import WorldConfig  # noqa: PLC0415

    source = to_dataclass(cfg.source, SourceConfig) if "source" in cfg else SourceConfig()
    world = to_dataclass(cfg.world, WorldConfig) if "world" in cfg else None
    nusc = to_dataclass(cfg.nuscenes, NuScenesConfig) if "nuscenes" in cfg else None
    return open_source(source, cfg.data_root, world=world, nuscenes=nusc, device=device)


def label_store_for(cfg: DictConfig, labels: str) -> LabelStore | None:
    """The pseudo-label store to draw and to take masks from (PredictConfig.labels)."""
    if labels == LABELS_NONE:
        return None
    if labels != LABELS_AUTO:
        return LabelStore.open(labels)
    resolved = OmegaConf.select(cfg, "resolved.label_store")
    named = OmegaConf.select(cfg, "data.label_store")
    for folder in (resolved, named):
        if folder and folder != LABELS_AUTO and (Path(folder) / "index.json").is_file():
            return LabelStore.open(folder)
    return None


def _device(name: str) -> torch.device:
    return torch.device("cuda" if name == "auto" and torch.cuda.is_available() else ("cpu" if name == "auto" else name))


def predict_split(pc: PredictConfig) -> PredictOutputs:
    """Run the checkpoint over the split and write everything the module docstring lists."""
    from mapping.labels.export_maptr import maptr_from_ego_pose, maptr_results  # noqa: PLC0415
    from mapping.train.run import eval_dataset  # noqa: PLC0415 (the label pipeline's imports)
    from mapping.viz.plots import save_figure  # noqa: PLC0415
    from mapping.viz.predictions import QualitativeSample, pick_tokens, qualitative_figure  # noqa: PLC0415

    state, config = read_checkpoint(pc.checkpoint)
    cfg = run_config(config, pc.overrides)
    device = _device(pc.device)
    train = to_dataclass(cfg.train, TrainConfig)
    data = to_dataclass(cfg.data, DataConfig)
    model = MapModel(to_dataclass(cfg.model, ModelConfig))
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise DataError(f"{pc.checkpoint}: weights do not fit the run's model config ({str(e)[:400]})") from e
    model.to(device)
    store = open_store(cfg, str(device))
    dataset = eval_dataset(store, data, TargetSpec.of(model), pc.split)
    if dataset is None:
        raise DataError(f"split {pc.split!r}: no keyframes in {store.root}")
    loader = DataLoader(dataset, batch_size=pc.batch_size or train.eval_batch_size, collate_fn=collate)
    log.info("predict: %s over %d %s samples on %s", pc.checkpoint, len(dataset), pc.split, device)
    amp = train.amp and device.type == "cuda"
    preds = predict(model, loader, device, pc.max_predictions or train.eval_max_predictions, amp, progress=True)
    gt = dataset.ground_truth()
    labels = label_store_for(cfg, pc.labels)
    if labels is not None:
        labels.check_data(store.provenance, "predict labels")  # a store of other data would draw wrong masks
    covered = {t: labels.read(t) for t in gt if t in labels} if labels is not None else {}
    grid = labels.grid if labels is not None else None
    masks = {t: BevMask(label.mask, grid) for t, label in covered.items()}
    full_masks = masks if masks and len(masks) == len(gt) else None
    results = tuple(evaluate(preds, gt, full_masks))

    out = Path(pc.out_dir) if pc.out_dir else Path(pc.checkpoint).resolve().parent.parent / "predictions" / pc.split
    written = [out / "predictions.json", out / "gt.json", out / "nuscmap_results.json"]
    made_from = store.provenance  # the evaluator checks that its inputs record the same data (mapping.eval.io)
    save_predictions(written[0], preds, provenance=made_from)
    save_ground_truth(written[1], gt, provenance=made_from)
    written += [Path(f"{written[0]}.provenance.json"), Path(f"{written[1]}.provenance.json")]
    frames = {k.sample.token: k for k in dataset.frames}
    maptr_from = {t: maptr_from_ego_pose(frames[t].sample.ego_to_world, frames[t].lidar_to_ego) for t in preds}
    atomic_write_json(written[2], maptr_results(preds, maptr_from))
    if full_masks is not None:
        save_masks(out / "masks.npz", full_masks, provenance=made_from)
        written.append(out / "masks.npz")
    table = markdown_table(list(results), per_threshold=True)
    write_results(out / "eval.json", {r.mode: r.to_dict() for r in results}, out / "eval.md", table)
    written += [out / "eval.json", out / "eval.md"]
    for token in pick_tokens(list(gt), pc.figures):
        label = covered.get(token)
        sample = QualitativeSample(token, gt[token], preds.get(token, ()), label.vectors if label else None,
                                   masks.get(token))  # fmt: skip
        path = out / "figures" / f"{_SAFE.sub('_', token)}.png"
        save_figure(qualitative_figure([sample], pc.min_score), path)
        written.append(path)
    return PredictOutputs(out, len(gt), results, tuple(written))
