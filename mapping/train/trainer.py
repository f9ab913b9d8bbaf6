"""The training loop: optimiser, schedule, AMP, checkpoints, logs, evaluation and the run report.

A step is: model forward (fp16 autocast on CUDA), assignment per decoder layer and
sample (mapping.train.matching), losses (mapping.train.losses), backward, gradient
clipping, AdamW step, LR schedule step. The schedule counts optimiser steps:
lr(step) = lr x cosine(step / total) x warm-up(step), cosine from 1 down to
min_lr_ratio over epochs x steps-per-epoch, warm-up linear from warmup_ratio to 1
over warmup_iters (mmcv's CosineAnnealing + linear warm-up, as MapTR trains).

train.init_from starts the model from another run's weights (semi-supervised fine-tuning);
the optimiser, schedule and counters start fresh.
train.extend_by_steps_of adds another run's optimiser steps to the schedule as whole epochs
(a GT-only control with as many steps as pre-training + fine-tuning); its weights are not loaded.

Files under train.log_dir (rank 0): tb/ (TensorBoard scalars), checkpoints/last.pt
and epoch_<k>.pt, report.json and report.md. A checkpoint holds the model, optimiser,
schedule, grad scaler, step counters and RNG states; resuming from one continues the
run exactly (a stop in the middle of an epoch skips that epoch's consumed batches).
"""

from __future__ import annotations

import io
import logging
import math
import statistics
import time
from contextlib import nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import DataLoader

from mapping.data.io import DataError, atomic_write_bytes, atomic_write_json
from mapping.eval.chamfer_ap import ChamferApResult, markdown_table
from mapping.eval.lengths import LengthStats, length_stats
from mapping.model.model import MapModel
from mapping.train import ddp
from mapping.train.config import TrainConfig
from mapping.train.dataset import Batch, MapDataset, collate
from mapping.train.evaluation import evaluate, mean_ap_summary, predict
from mapping.train.losses import Losses, MapCriterion
from mapping.train.matching import Assigner
from mapping.train.run_report import EpochRecord, EvalEntry, RunReport
from mapping.train.semisup import checkpoint_steps, flatten_config, load_pretrained_weights

log = logging.getLogger("mapping.train")


def build_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with two groups: the backbone at lr x backbone_lr_mult, everything else at lr."""
    backbone, rest = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (backbone if name.startswith("backbone.") else rest).append(p)
    groups = [{"params": rest, "lr": cfg.lr, "name": "heads"}]
    if backbone:
        groups.append({"params": backbone, "lr": cfg.lr * cfg.backbone_lr_mult, "name": "backbone"})
    return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)


def lr_factor(step: int, total_steps: int, cfg: TrainConfig) -> float:
    """LR multiplier at an optimiser step: cosine to min_lr_ratio x linear warm-up."""
    progress = min(step / max(total_steps, 1), 1.0)
    factor = cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
    if step < cfg.warmup_iters:
        factor *= cfg.warmup_ratio + (1.0 - cfg.warmup_ratio) * step / cfg.warmup_iters
    return factor


@dataclass
class TrainState:
    epoch: int = 0  # completed epochs
    step: int = 0  # optimiser steps taken
    history: list[EpochRecord] = field(default_factory=list)
    evals: list[EvalEntry] = field(default_factory=list)

    def to_json(self) -> dict:
        """Plain JSON types only (a checkpoint stays loadable without pickled classes)."""
        return {"epoch": self.epoch, "step": self.step, "history": [h.to_json() for h in self.history],
                "evals": [e.to_json() for e in self.evals]}

    @staticmethod
    def from_json(d: dict, where: str = "state") -> "TrainState":
        try:
            return TrainState(int(d["epoch"]), int(d["step"]),
                              [EpochRecord.from_json(h, f"{where}.history[{i}]") for i, h in enumerate(d["history"])],
                              [EvalEntry.from_json(e, f"{where}.evals[{i}]") for i, e in enumerate(d["evals"])])
        except (KeyError, TypeError) as e:
            raise DataError(f"{where}: not a training state (missing field {e!r})") from e


def _config_changes(old: dict, new: dict) -> list[str]:
    """Dotted keys whose values differ between two run configs (both empty: none)."""
    if not old or not new:
        return []
    a, b = flatten_config(old), flatten_config(new)
    return sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))


class Trainer:
    """Owns model, data, optimiser and logs of one run; `fit()` trains, evaluates and reports."""

    def __init__(
        self,
        model: MapModel,
        train_set: MapDataset,
        cfg: TrainConfig,
        assigner: Assigner,
        *,
        device: torch.device,
        val_set: MapDataset | None = None,
        val_gt: dict | None = None,
        val_masks: dict | None = None,
        val_labels: dict | None = None,
        ctx: ddp.DistContext = ddp.DistContext(),
        seed: int = 0,
        config: dict | None = None,
    ):
        self.cfg, self.device, self.ctx, self.assigner, self.seed = cfg, device, ctx, assigner, seed
        self.model = model.to(device)
        last = Path(cfg.log_dir) / "checkpoints" / "last.pt" if cfg.log_dir else None
        if cfg.init_from and not (cfg.resume and last is not None and last.is_file()):  # resuming wins
            load_pretrained_weights(self.model, cfg.init_from)  # weights only
            if ctx.is_main:
                log.info("model weights from %s (train.init_from)", cfg.init_from)
        unused = cfg.loss.pv_weight == 0 or cfg.loss.bev_weight == 0  # heads outside the loss
        self.net = ddp.wrap(self.model, ctx, device, find_unused=unused)
        self.criterion = MapCriterion(cfg.loss, ddp.reduce_mean if ctx.distributed else None)
        self.train_set, self.val_set, self.val_gt, self.val_masks = train_set, val_set, val_gt, val_masks
        self.val_labels = val_labels  # {token: VectorMap} pseudo-labels of the val samples: length diagnostics
        pin = device.type == "cuda"
        n = train_set.cfg.num_workers
        self.loader, self.sampler = ddp.train_loader(train_set, cfg.batch_size, ctx, seed, collate, n, pin)
        if cfg.extend_by_steps_of:  # an equal-total-steps control: the other run's steps as extra epochs
            extra = -(-checkpoint_steps(cfg.extend_by_steps_of) // max(len(self.loader), 1))
            cfg = self.cfg = replace(cfg, epochs=cfg.epochs + extra)
            if ctx.is_main:
                log.info("%d more epochs (%d in all): the steps of %s (train.extend_by_steps_of)",
                         extra, cfg.epochs, cfg.extend_by_steps_of)  # fmt: skip
        self.optimizer = build_optimizer(self.model, cfg)
        self.total_steps = cfg.epochs * len(self.loader)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda step: lr_factor(step, self.total_steps, cfg)
        )
        self.amp = cfg.amp and device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp)
        self.state = TrainState()
        self.config = config or {}
        self.log_dir = Path(cfg.log_dir) if cfg.log_dir else None
        self.writer = None
        if self.log_dir is not None and ctx.is_main:
            from torch.utils.tensorboard import SummaryWriter  # noqa: PLC0415 (import cost only when logging)

            self.writer = SummaryWriter(str(self.log_dir / "tb"))
        if cfg.resume and self.log_dir is not None and (self.log_dir / "checkpoints" / "last.pt").is_file():
            self.load_checkpoint(self.log_dir / "checkpoints" / "last.pt")
        self._step_times: list[float] = []
        self._data_times: list[float] = []

    # ------------------------------------------------------------------ one step

    def autocast(self):
        return torch.autocast("cuda", dtype=torch.float16) if self.amp else nullcontext()

    def train_step(self, batch: Batch) -> Losses:
        batch = batch.to(self.device, non_blocking=True)
        with self.autocast():
            outputs = self.net(batch.images, batch.intrinsics, batch.cam_to_ego, batch.img_aug)
        losses = self.criterion(outputs, batch, self.assigner(outputs, batch))
        self._optimise(losses)
        return losses

    def _optimise(self, losses: Losses) -> None:
        if not torch.isfinite(losses.total):
            bad = [k for k, v in losses.terms.items() if not torch.isfinite(v)]
            raise FloatingPointError(f"non-finite loss at step {self.state.step}: {bad}")
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(losses.total).backward()
        if self.cfg.grad_clip > 0:
            self.scaler.unscale_(self.optimizer)
            nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        self.state.step += 1

    # ------------------------------------------------------------------ epochs

    def _done(self) -> bool:
        return self.state.epoch >= self.cfg.epochs or (0 < self.cfg.max_steps <= self.state.step)

    def train_epoch(self, epoch: int) -> dict[str, float]:
        """One pass over this rank's shard (resumed mid-epoch: the consumed batches are skipped)."""
        self.net.train()
        self.sampler.set_epoch(epoch)
        self.train_set.set_epoch(epoch)
        skip = self.state.step - epoch * len(self.loader)
        sums: dict[str, float] = {}
        count = 0
        t_data = time.perf_counter()
        for i, batch in enumerate(self.loader):
            if i < skip:
                t_data = time.perf_counter()
                continue
            if 0 < self.cfg.max_steps <= self.state.step:
                break
            t0 = time.perf_counter()
            losses = self.train_step(batch)
            terms = {k: float(v) for k, v in losses.terms.items()}  # synchronises: the step time is complete
            t1 = time.perf_counter()
            self._data_times.append(t0 - t_data)
            self._step_times.append(t1 - t0)
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v
            count += 1
            if self.ctx.is_main and self.state.step % self.cfg.log_every == 0:
                self._log_step(terms, t1 - t0)
            t_data = time.perf_counter()
        means = {k: v / max(count, 1) for k, v in sums.items()}
        if self.ctx.distributed and means:
            keys = sorted(means)
            avg = ddp.reduce_mean(torch.tensor([means[k] for k in keys], device=self.device))
            means = dict(zip(keys, avg.tolist()))
        return means

    def _log_step(self, terms: dict[str, float], seconds: float) -> None:
        step = self.state.step
        lrs = {g.get("name", str(i)): g["lr"] for i, g in enumerate(self.optimizer.param_groups)}
        log.info("step %d loss %.4f (%.0f ms) lr %s", step, terms["loss"], seconds * 1e3, lrs)
        if self.writer is not None:
            for k, v in terms.items():
                self.writer.add_scalar(f"train/{k}", v, step)
            for k, v in lrs.items():
                self.writer.add_scalar(f"lr/{k}", v, step)
            self.writer.add_scalar("time/step_s", seconds, step)

    def evaluate(self) -> list[ChamferApResult]:
        """Chamfer AP of the current model on the validation set (rank 0; others get [])."""
        return self._evaluate()[0]

    def _evaluate(self) -> tuple[list[ChamferApResult], LengthStats | None]:
        """AP and the per-class length diagnostics (mapping.eval.lengths) from one pass of predictions."""
        if self.val_set is None or not self.ctx.is_main:
            return [], None
        workers = self.val_set.cfg.num_workers
        loader = DataLoader(self.val_set, batch_size=self.cfg.eval_batch_size, collate_fn=collate, num_workers=workers)
        preds = predict(self.model, loader, self.device, self.cfg.eval_max_predictions, self.amp)
        gt = self.val_gt if self.val_gt is not None else {k.sample.token: k.sample.map_ego for k in self.val_set.frames}
        return evaluate(preds, gt, self.val_masks), length_stats(preds, gt, self.val_masks, self.val_labels)

    def _record_eval(self, results: list[ChamferApResult], lengths: LengthStats | None = None) -> None:
        if not results:
            return
        entry = EvalEntry(self.state.epoch, self.state.step, tuple(results),
                          markdown_table(results, per_threshold=True), lengths)  # fmt: skip
        self.state.evals.append(entry)
        log.info("epoch %d validation AP\n%s", self.state.epoch, entry.markdown)
        if self.writer is not None:
            for k, v in mean_ap_summary(results).items():
                self.writer.add_scalar(f"val/{k}", v, self.state.step)

    def fit(self) -> RunReport:
        t0 = time.perf_counter()
        while not self._done():
            epoch = self.state.epoch
            means = self.train_epoch(epoch)
            finished = self.state.step >= (epoch + 1) * len(self.loader)  # False: stopped by max_steps
            if finished:
                self.state.epoch += 1
                self.state.history.append(EpochRecord(self.state.epoch, self.state.step, means))
            last = self._done()
            if self.cfg.eval_every and finished and self.state.epoch % self.cfg.eval_every == 0 and not last:
                self._record_eval(*self._evaluate())
                ddp.barrier(self.ctx)
            if last or (finished and self.state.epoch % self.cfg.checkpoint_every == 0):
                self._checkpoint(epoch_file=finished)
        self._record_eval(*self._evaluate())
        ddp.barrier(self.ctx)
        report = self.report(time.perf_counter() - t0)
        if self.ctx.is_main and self.log_dir is not None:
            atomic_write_json(self.log_dir / "report.json", report.to_json())
            atomic_write_bytes(self.log_dir / "report.md", report.markdown().encode())
        if self.writer is not None:
            self.writer.flush()
        return report

    def report(self, seconds: float) -> RunReport:
        med = lambda xs: statistics.median(xs) if xs else 0.0  # noqa: E731
        return RunReport(
            name=self.cfg.name,
            device=str(self.device),
            world_size=self.ctx.world_size,
            epochs=self.state.epoch,
            steps=self.state.step,
            train_samples=len(self.train_set),
            val_samples=len(self.val_set) if self.val_set is not None else 0,
            seconds=seconds,
            step_seconds_median=med(self._step_times),
            data_seconds_median=med(self._data_times),
            losses=self.state.history[-1].losses if self.state.history else {},
            history=tuple(self.state.history),
            evals=tuple(self.state.evals),
            config=self.config,
        )

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "state": self.state.to_json(),
            "rng": {
                "torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            },
            "config": self.config,
        }

    def _checkpoint(self, epoch_file: bool) -> None:
        if self.ctx.is_main and self.log_dir is not None:
            buf = io.BytesIO()
            torch.save(self.state_dict(), buf)
            folder = self.log_dir / "checkpoints"
            atomic_write_bytes(folder / "last.pt", buf.getvalue())
            if epoch_file:
                atomic_write_bytes(folder / f"epoch_{self.state.epoch}.pt", buf.getvalue())
        ddp.barrier(self.ctx)

    def load_checkpoint(self, path: str | Path) -> None:
        ckpt = torch.load(path, map_location=self.device, weights_only=False)
        for key in ("model", "optimizer", "scheduler", "scaler", "state", "rng"):
            if key not in ckpt:
                raise ValueError(f"{path}: checkpoint has no field {key!r}")
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.scaler.load_state_dict(ckpt["scaler"])
        self.state = TrainState.from_json(ckpt["state"], f"{path}: state")
        changed = _config_changes(ckpt.get("config") or {}, self.config)
        if changed:
            log.warning("resuming %s with a different config: %s", path, ", ".join(changed[:10]))
        torch.set_rng_state(ckpt["rng"]["torch"].cpu())
        if ckpt["rng"]["cuda"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([s.cpu() for s in ckpt["rng"]["cuda"]])
        log.info("resumed from %s at epoch %d, step %d", path, self.state.epoch, self.state.step)
