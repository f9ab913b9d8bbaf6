"""`train(run)`: one training run from a typed run config (scripts/train.py, the report's workers, tests).

Opens the data source (the synthetic world is simulated on first use), builds the trainer
(mapping.train.run.build_trainer: pseudo-labels built or reused through mapping.labels.pipeline
when data.label_store=auto), trains, evaluates and writes the run report into train.log_dir.
+exp=semisup without train.init_from first composes its pre-training run (semisup.pretrain_exp
with the forwarded overrides, mapping.train.semisup) and trains it here unless a finished run
of the same config is in its log dir.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import torch

from mapping.run_config import RunConfig, compose_run
from mapping.train.config import LABEL_STORE_AUTO
from mapping.train.run_report import RunReport

log = logging.getLogger("train")


def is_cpu(device: str) -> bool:
    return device == "cpu" or (device == "auto" and not torch.cuda.is_available())


def warn_gpu_recon_on_cpu(run: RunConfig, store) -> None:
    """Label generation with the GPU reconstruction preset on a CPU: say so before it starts."""
    from mapping.labels.pipeline import label_store_root  # noqa: PLC0415 (heavy: reconstruction stack)

    if run.data.targets != "pseudo" or run.data.label_store != LABEL_STORE_AUTO or run.recon_choice != "default":
        return
    if None in (run.recon, run.segmenter, run.post):
        return
    if (label_store_root(store, run.recon, run.segmenter, run.post, run.data_root) / "index.json").is_file():
        return
    log.warning("building pseudo-labels with recon=default (the GPU preset, %.2f m surfels) on a CPU: this takes "
                "hours; recon=cpu is the CPU preset", run.recon.spacing)


def pretrained_checkpoint(run: RunConfig, overrides: Sequence[str]) -> str:
    """+exp=semisup without train.init_from: the pre-training run's last checkpoint, trained here unless finished."""
    from mapping.train.semisup import pretrain_overrides, reusable_checkpoint  # noqa: PLC0415

    pre_overrides = pretrain_overrides(overrides, run.semisup)
    pre = compose_run(pre_overrides)
    log_dir = pre.train.log_dir
    ckpt = reusable_checkpoint(log_dir, pre.container)
    if ckpt is None:
        log.info("semisup: pre-training first (%s) in %s", " ".join(pre_overrides), log_dir)
        train(pre, pre_overrides)  # the same run as `scripts/train.py <overrides>`
        ckpt = Path(log_dir) / "checkpoints" / "last.pt"  # written before the run's last barrier (every rank sees it)
    else:
        log.info("semisup: reusing the finished pre-training run %s", log_dir)
    return str(ckpt)


def train(run: RunConfig, overrides: Sequence[str] = ()) -> RunReport:
    """Train, evaluate and report one run; `overrides` are the ones it was composed with (semisup forwards them)."""
    from dataclasses import replace  # noqa: PLC0415

    from mapping.data.source import open_source  # noqa: PLC0415 (heavy: warp, simulator)
    from mapping.train import ddp  # noqa: PLC0415
    from mapping.train.run import build_trainer  # noqa: PLC0415
    from mapping.train.rundir import RunLock  # noqa: PLC0415

    if run.train.log_dir and os.environ.get("RANK", "0") == "0":  # a run folder in use: fail before any work
        RunLock.check(run.train.log_dir)
    if run.semisup is not None and not run.train.init_from:  # +exp=semisup: pre-train first, or reuse that run
        init = pretrained_checkpoint(run, overrides)
        run = replace(run, train=replace(run.train, init_from=init),
                      container={**run.container, "train": {**run.container.get("train", {}), "init_from": init}})
    if is_cpu(run.device):
        torch.set_num_threads(run.threads)
    store = open_source(run.source, run.data_root, world=run.world, nuscenes=run.nuscenes, device=run.device)
    if is_cpu(run.device):
        warn_gpu_recon_on_cpu(run, store)
    trainer = build_trainer(
        store, run.data, run.train, run.model, run.assign, run.segmenter,
        device=run.device, seed=run.seed, config=run.container, recon_cfg=run.recon, data_root=run.data_root,
        post_cfg=run.post,
    )  # fmt: skip
    report = trainer.fit()
    ddp.shutdown(trainer.ctx)
    return report


def final_map(report: RunReport) -> float:
    """The last validation's full-range mAP (NaN without a validation split)."""
    last = report.last_eval
    full = last.result("full") if last is not None else None
    return float(full.mean_ap) if full is not None else float("nan")
