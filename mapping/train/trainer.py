"""The training loop: optimiser, schedule, AMP, checkpoints, logs, evaluation and the run report.

A step is: model forward (fp16 autocast on CUDA), assignment per decoder layer and
sample (mapping.train.assign.matching), losses (mapping.train.losses), backward, gradient
clipping, AdamW step, LR schedule step. The schedule counts optimiser steps:
lr(step) = lr x cosine(step / total) x warm-up(step), cosine from 1 down to
min_lr_ratio over epochs x steps-per-epoch, warm-up linear from warmup_ratio to 1
over warmup_iters (mmcv's CosineAnnealing + linear warm-up, as MapTR trains).

train.init_from starts the model from another run's weights (semi-supervised fine-tuning);
the optimiser, schedule and counters start fresh.
train.extend_by_steps_of adds another run's optimiser steps to the schedule as whole epochs
(a GT-only control with as many steps as pre-training + fine-tuning); its weights are not loaded.

Files under train.log_dir (rank 0): run.lock while a process trains there (mapping.train.rundir:
a second process gets an error), tb/ (TensorBoard scalars, from the first logged step, and at
each evaluation a figure of train.eval_figures validation samples: predictions over GT and the
observed mask, mapping.viz.predictions), checkpoints/last.pt and epoch_<k>.pt, report.json and
report.md. Rank 0 shows a progress bar with ETA over the run's optimiser steps (and one per
evaluation) on an interactive terminal (mapping.train.progress). A checkpoint holds the model,
optimiser, schedule, grad scaler, step counters, RNG states and the run's config; resuming from
one continues the run exactly (a stop in the middle of an epoch skips that epoch's consumed
batches). Checkpoints are read weights-only (mapping.data.checkpoint). Resuming under another
config (keys outside semisup.RESUME_NEUTRAL_KEYS) is an error unless train.resume=force.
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

from mapping.data.checkpoint import load_checkpoint, require_fields
from mapping.data.io import DataError, atomic_write_bytes, atomic_write_json, remove_stale_temporaries
from mapping.eval.chamfer_ap import ChamferApResult, markdown_table
from mapping.eval.lengths import LengthStats, length_stats
from mapping.model.model import MapModel
from mapping.train import accelerate, ddp
from mapping.train.config import RESUME_FORCE, TrainConfig
from mapping.train.dataset import Batch, MapDataset, collate
from mapping.train.device_data import DeviceData, data_path
from mapping.train.evaluation import evaluate, mean_ap_summary, predict
from mapping.train.losses import Losses, MapCriterion
from mapping.train.assign.matching import Assigner
from mapping.train.progress import bar_and_logs
from mapping.train.run_report import EpochRecord, EvalEntry, RunReport
from mapping.train.rundir import RunLock
from mapping.train.semisup import RESUME_NEUTRAL_KEYS, check_fits, checkpoint_steps, config_differences
from mapping.train.semisup import load_pretrained_weights

log = logging.getLogger("mapping.train")


def build_optimizer(model: nn.Module, cfg: TrainConfig, fused: bool = False) -> torch.optim.AdamW:
    """AdamW with two groups: the backbone at lr x backbone_lr_mult, everything else at lr.

    fused (CUDA): one kernel for the update, and GradScaler then skips inf / NaN steps on the device
    instead of reading found_inf on the host (no synchronisation)."""
    backbone, rest = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (backbone if name.startswith("backbone.") else rest).append(p)
    groups = [{"params": rest, "lr": cfg.lr, "name": "heads"}]
    if backbone:
        groups.append({"params": backbone, "lr": cfg.lr * cfg.backbone_lr_mult, "name": "backbone"})
    return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=fused or None)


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


class ResumeConfigError(ValueError):
    """A run folder's checkpoint was made under another config and train.resume is not "force"."""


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
        self.log_dir = Path(cfg.log_dir) if cfg.log_dir else None
        # one process owns the run folder (mapping.train.rundir); released by fit(), or here when start-up fails
        self._lock = RunLock.acquire(self.log_dir) if self.log_dir is not None and ctx.is_main else None
        try:
            self._setup(model, train_set, cfg, ctx, val_set, val_gt, val_masks, val_labels, config)
        except BaseException:
            self.close()
            raise
        self._step_times: list[float] = []
        self._data_times: list[float] = []

    def _setup(self, model, train_set, cfg, ctx, val_set, val_gt, val_masks, val_labels, config) -> None:
        device, seed = self.device, self.seed
        self.model = model.to(device)
        last = self.log_dir / "checkpoints" / "last.pt" if self.log_dir is not None else None
        if self._lock is not None:
            remove_stale_temporaries(last.parent)  # half-written checkpoints of a killed run
        if cfg.init_from and not (cfg.resume and last is not None and last.is_file()):  # resuming wins
            load_pretrained_weights(self.model, cfg.init_from)  # weights only
            if ctx.is_main:
                log.info("model weights from %s (train.init_from)", cfg.init_from)
        unused = cfg.loss.pv_weight == 0 or cfg.loss.bev_weight == 0  # heads outside the loss
        self.net = ddp.wrap(self.model, ctx, device, find_unused=unused)
        self.criterion = MapCriterion(cfg.loss, ddp.reduce_mean if ctx.distributed else None)
        self.train_set, self.val_set, self.val_gt, self.val_masks = train_set, val_set, val_gt, val_masks
        self.val_labels = val_labels  # token -> pseudo-label VectorMap of validation samples: figures, length diagnostics
        self._bar = None  # the run's progress bar while fit() runs
        pin = device.type == "cuda"
        n = train_set.cfg.num_workers
        self.loader, self.sampler = ddp.train_loader(train_set, cfg.batch_size, ctx, seed, collate, n, pin)
        if data_path(cfg, train_set, device) == "device":  # the same batches, built on the device
            self.loader = DeviceData(train_set, cfg.batch_size, self.sampler, device)
        self.forward = self._forward_fn(cfg, device)
        if cfg.extend_by_steps_of:  # an equal-total-steps control: the other run's steps as extra epochs
            extra = -(-checkpoint_steps(cfg.extend_by_steps_of) // max(len(self.loader), 1))
            cfg = self.cfg = replace(cfg, epochs=cfg.epochs + extra)
            if ctx.is_main:
                log.info("%d more epochs (%d in all): the steps of %s (train.extend_by_steps_of)",
                         extra, cfg.epochs, cfg.extend_by_steps_of)  # fmt: skip
        self.optimizer = build_optimizer(self.model, cfg, fused=device.type == "cuda")
        self.total_steps = cfg.epochs * len(self.loader)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda step: lr_factor(step, self.total_steps, cfg)
        )
        self.amp = cfg.amp and device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp)
        self.state = TrainState()
        self.config = config or {}
        self._writer = None  # TensorBoard, made at the first write: a run that fails before training leaves no tb/
        if cfg.resume and last is not None and last.is_file():
            self.load_checkpoint(last)

    @property
    def writer(self):
        """The run's TensorBoard SummaryWriter (rank 0 with a log_dir; None otherwise), created on first use."""
        if self._writer is None and self.log_dir is not None and self.ctx.is_main:
            from torch.utils.tensorboard import SummaryWriter  # noqa: PLC0415 (import cost only when logging)

            self._writer = SummaryWriter(str(self.log_dir / "tb"))
        return self._writer

    def close(self) -> None:
        """Flush the logs and give up the run folder (fit() calls it; idempotent)."""
        writer, self._writer = getattr(self, "_writer", None), None
        if writer is not None:
            writer.close()
        lock, self._lock = getattr(self, "_lock", None), None
        if lock is not None:
            lock.release()

    # ------------------------------------------------------------------ one step

    def autocast(self):
        return torch.autocast("cuda", dtype=torch.float16) if self.amp else nullcontext()

    def _forward_fn(self, cfg: TrainConfig, device: torch.device):
        """The model call of a step: eager, compiled, or replayed from CUDA graphs (mapping.train.accelerate)."""
        net = accelerate.compiled(self.net, cfg.compile)
        if cfg.cuda_graphs and device.type == "cuda" and not self.ctx.distributed:
            return accelerate.GraphedModel(net, cfg.batch_size, cfg.amp)
        if cfg.cuda_graphs and self.ctx.is_main:
            log.warning("train.cuda_graphs needs one CUDA process; training eagerly")
        return net

    def train_step(self, batch: Batch) -> Losses:
        """One optimiser step; on CUDA without host synchronisation (the plain assignment; the mask-aware one
        reads one flag per problem), so the loop checks the losses for NaN / inf where it syncs anyway."""
        batch = batch.to(self.device, non_blocking=True)
        with self.autocast():
            outputs = self.forward(batch.images, batch.intrinsics, batch.cam_to_ego, batch.img_aug)
        losses = self.criterion(outputs, batch, self.assigner(outputs, batch))
        self._optimise(losses)
        return losses

    def _check_finite(self, names, values) -> None:
        bad = [k for k, v in zip(names, values) if not math.isfinite(v)]
        if bad:
            raise FloatingPointError(f"non-finite loss at step {self.state.step}: {bad}")

    def _optimise(self, losses: Losses) -> None:
        if self.device.type != "cuda":  # free on a CPU: check before stepping, as always
            names, values = losses.stacked()
            self._check_finite(names, values.tolist())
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
        names, sums = (), None  # the terms summed on the device: read back at log steps and the epoch's end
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
            names, values = losses.stacked()
            sums = values if sums is None else sums + values
            t1 = time.perf_counter()  # on CUDA the time to issue the step (the queue evens it out)
            self._data_times.append(t0 - t_data)
            self._step_times.append(t1 - t0)
            count += 1
            log_now = self.ctx.is_main and self.state.step % self.cfg.log_every == 0
            # reading the terms synchronises: on CUDA only at log steps (the bar shows the last logged loss)
            if log_now or (self._bar is not None and self.device.type != "cuda"):
                terms = dict(zip(names, values.tolist()))
                self._check_finite(names, terms.values())
                if self._bar is not None:
                    self._bar.set_postfix(epoch=f"{epoch + 1}/{self.cfg.epochs}", loss=f"{terms['loss']:.3f}", refresh=False)
                if log_now:
                    self._log_step(terms, t1 - t0)
            if self._bar is not None:
                self._bar.update(1)
            t_data = time.perf_counter()
        totals = sums.tolist() if sums is not None else []
        self._check_finite(names, totals)
        means = {k: v / max(count, 1) for k, v in zip(names, totals)}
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
        preds = predict(self.model, loader, self.device, self.cfg.eval_max_predictions, self.amp, self.cfg.progress)
        gt = self.val_gt if self.val_gt is not None else {k.sample.token: k.sample.map_ego for k in self.val_set.frames}
        self._log_figures(preds, gt)
        return evaluate(preds, gt, self.val_masks), length_stats(preds, gt, self.val_masks, self.val_labels)

    def _log_figures(self, preds: dict, gt: dict) -> None:
        """train.eval_figures validation samples (the same at every evaluation) to TensorBoard."""
        if self.writer is None or not self.cfg.eval_figures:
            return
        from mapping.viz.predictions import QualitativeSample, pick_tokens, qualitative_figure  # noqa: PLC0415

        masks, labels = self.val_masks or {}, self.val_labels or {}
        samples = [QualitativeSample(t, gt[t], preds.get(t, ()), labels.get(t), masks.get(t))
                   for t in pick_tokens(list(gt), self.cfg.eval_figures)]  # fmt: skip
        title = f"{self.cfg.name}, epoch {self.state.epoch}, step {self.state.step}"
        self.writer.add_figure("val/predictions", qualitative_figure(samples, title=title), self.state.step)

    def _record_eval(self, results: list[ChamferApResult], lengths: LengthStats | None = None,
                     final: bool = False) -> None:
        """Keep an evaluation in the run's state; logs its table (the final one: one line, the run's summary
        prints the table once: mapping.train.summary)."""
        if not results:
            return
        entry = EvalEntry(self.state.epoch, self.state.step, tuple(results),
                          markdown_table(results, per_threshold=True), lengths)  # fmt: skip
        self.state.evals.append(entry)
        if final:
            log.info("epoch %d validation mAP %s", self.state.epoch,
                     ", ".join(f"{r.mode} {100 * r.mean_ap:.1f} %" for r in results))  # fmt: skip
        else:
            log.info("epoch %d validation AP\n%s", self.state.epoch, entry.markdown)
        if self.writer is not None:
            for k, v in mean_ap_summary(results).items():
                self.writer.add_scalar(f"val/{k}", v, self.state.step)

    def fit(self) -> RunReport:
        try:
            return self._fit()
        finally:
            self.close()

    def _fit(self) -> RunReport:
        t0 = time.perf_counter()
        total = min(self.total_steps, self.cfg.max_steps) if self.cfg.max_steps else self.total_steps
        with bar_and_logs(self.cfg.progress and self.ctx.is_main, total=total, initial=min(self.state.step, total),
                          desc=f"train {self.cfg.name}", unit="step") as self._bar:  # fmt: skip
            self._train_epochs()
        self._bar = None
        self._record_eval(*self._evaluate(), final=True)
        ddp.barrier(self.ctx)
        report = self.report(time.perf_counter() - t0)
        if self.ctx.is_main and self.log_dir is not None:
            atomic_write_json(self.log_dir / "report.json", report.to_json())
            atomic_write_bytes(self.log_dir / "report.md", report.markdown().encode())
        return report

    def _train_epochs(self) -> None:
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
        """Continue the run saved in `path` (weights-only load); its config must match unless train.resume=force."""
        ckpt = load_checkpoint(path, "resume (train.resume)", map_location=self.device)
        require_fields(ckpt, ("model", "optimizer", "scheduler", "scaler", "state", "rng"), path, "resume")
        changed = config_differences(ckpt.get("config") or {}, self.config, RESUME_NEUTRAL_KEYS)
        if changed:
            shown = ", ".join(changed[:10]) + (" ..." if len(changed) > 10 else "")
            if self.cfg.resume != RESUME_FORCE:
                raise ResumeConfigError(
                    f"{path}: this run folder holds a run of another config ({len(changed)} key(s) differ: {shown}); "
                    f"resuming would continue (or report) its weights under this config. Give this run another "
                    f"train.name, pass train.resume={RESUME_FORCE} to continue it under the new config, or "
                    "train.resume=false to start it afresh"
                )
            log.warning("resuming %s under a changed config (train.resume=%s): %s", path, RESUME_FORCE, shown)
        check_fits(self.model, ckpt["model"], path, "resume")
        self.model.load_state_dict(ckpt["model"])
        try:
            self.optimizer.load_state_dict(ckpt["optimizer"])
            self.scheduler.load_state_dict(ckpt["scheduler"])
            self.scaler.load_state_dict(ckpt["scaler"])
            self.state = TrainState.from_json(ckpt["state"], f"{path}: state")
            torch.set_rng_state(ckpt["rng"]["torch"].cpu())
            if ckpt["rng"]["cuda"] and torch.cuda.is_available():
                torch.cuda.set_rng_state_all([s.cpu() for s in ckpt["rng"]["cuda"]])
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as e:
            raise ValueError(f"resume: {path}: the optimiser / schedule / counter / RNG state does not fit this "
                             f"run ({type(e).__name__}: {e})") from None
        log.info("resumed from %s at epoch %d, step %d", path, self.state.epoch, self.state.step)
