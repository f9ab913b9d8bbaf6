"""Train the online map model (Hydra entry point).

    python scripts/train.py +exp=gt              # MapTRv2 on the world's GT map
    python scripts/train.py +exp=singletrip      # PseudoMapTrainer on single-trip pseudo-labels (tau_m 0.3)
    python scripts/train.py +exp=multitrip       # ... on multi-trip pseudo-labels (tau_m 0.5)
    python scripts/train.py +exp=naive_single    # naive training on single-trip pseudo-labels (tau_m 0.5)
    python scripts/train.py +exp=naive_multi     # ... on multi-trip pseudo-labels
    python scripts/train.py +exp=ablation/r3_render_dir   # a row of the paper's Tab. 3 (conf/exp/ablation)
    python scripts/train.py -m +exp=semisup data.gt_fraction=0.05,0.1,0.25,0.5,1.0   # Fig. 7 (mapping.train.semisup)
    python scripts/train.py -m +exp=gt_fraction data.gt_fraction=0.05,0.1,0.25,0.5,1.0  # ... its GT-only twin
    torchrun --nproc_per_node 8 scripts/train.py +exp=multitrip model=r50 train.batch_size=4
    # on nuScenes (README; conf/source/nuscenes.yaml): the same experiments with source=nuscenes
    torchrun --nproc_per_node 8 scripts/train.py +exp=multitrip source=nuscenes nuscenes.dataroot=/data/nuscenes \
        nuscenes.train_scenes=geo_train.txt nuscenes.val_scenes=geo_val.txt model=r50 train.batch_size=4
    # on a CPU: the reconstruction preset for CPUs and the demo's tiny-model settings
    python scripts/train.py "+exp=[demo,multitrip]" recon=cpu train.name=cpu_multitrip

The world is simulated on first use (cached under data_root); the pseudo-label
experiments (data.label_store=auto) build their labels through mapping.labels.pipeline
(segment -> reconstruct -> BEV -> post -> label store, each stage cached, so every run
with the same recon / segmenter / post configs shares one store), on the run's device;
logs, checkpoints and the report go to train.log_dir. Everything else lives in mapping.train.
The experiments leave the reconstruction preset to the `recon` group: its default is the
reference's GPU setting (5 cm surfels); on a CPU pass recon=cpu (10 cm, ~4x fewer surfels),
or label generation takes hours.

On a CPU, `threads=N` sets torch's intra-op threads (default 1, as scripts/reconstruct.py):
on a shared machine a second thread waits at every op for a core another job holds, which
made the tiny model's step ~15x slower (12 s instead of 0.75 s) on the 2-core dev machine.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from engine.recon.config import ReconConfig
from mapping.configs import register_configs, to_dataclass
from mapping.data.nuscenes import NuScenesConfig
from mapping.data.synthetic.config import WorldConfig
from mapping.labels.post import PostConfig
from mapping.model.config import ModelConfig
from mapping.semantics.segmenters import SegmenterConfig
from mapping.train.assign import AssignConfig
from mapping.train.config import LABEL_STORE_AUTO, DataConfig, TrainConfig
from mapping.train.rundir import RunLock

log = logging.getLogger("train")

register_configs()


def warn_gpu_recon_on_cpu(cfg: DictConfig, data: DataConfig, store, recon: ReconConfig, seg, post) -> None:
    """Label generation with the GPU reconstruction preset on a CPU: say so before it starts."""
    from mapping.labels.pipeline import label_store_root  # noqa: PLC0415 (heavy: reconstruction stack)

    if data.targets != "pseudo" or data.label_store != LABEL_STORE_AUTO:
        return
    if HydraConfig.get().runtime.choices.get("recon") != "default":
        return
    if (label_store_root(store, recon, seg, post, cfg.data_root) / "index.json").is_file():
        return
    log.warning("building pseudo-labels with recon=default (the GPU preset, %.2f m surfels) on a CPU: this takes "
                "hours; recon=cpu is the CPU preset", recon.spacing)


def pretrained_checkpoint(cfg: DictConfig) -> str:
    """+exp=semisup without train.init_from: the pre-training run's last checkpoint, trained here unless finished."""
    from hydra import compose  # noqa: PLC0415

    from mapping.train.semisup import SemisupConfig, pretrain_overrides, reusable_checkpoint  # noqa: PLC0415

    overrides = pretrain_overrides(HydraConfig.get().overrides.task, to_dataclass(cfg.semisup, SemisupConfig))
    pre = compose("config", overrides=overrides)
    log_dir = OmegaConf.select(pre, "train.log_dir")
    ckpt = reusable_checkpoint(log_dir, OmegaConf.to_container(pre, resolve=True))
    if ckpt is None:
        log.info("semisup: pre-training first (%s) in %s", " ".join(overrides), log_dir)
        main.__wrapped__(pre)  # the same run as `scripts/train.py <overrides>`
        ckpt = Path(log_dir) / "checkpoints" / "last.pt"  # written before the run's last barrier (every rank sees it)
    else:
        log.info("semisup: reusing the finished pre-training run %s", log_dir)
    return str(ckpt)


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    from mapping.data.source import SourceConfig, open_source  # noqa: PLC0415 (heavy: warp, simulator)
    from mapping.train import ddp  # noqa: PLC0415
    from mapping.train.run import build_trainer  # noqa: PLC0415

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    OmegaConf.resolve(cfg)  # groups refer to root keys (data_root): resolve before splitting them
    if cfg.train.log_dir and os.environ.get("RANK", "0") == "0":  # a run folder in use: fail before any work
        RunLock.check(cfg.train.log_dir)
    if "semisup" in cfg and not cfg.train.init_from:  # +exp=semisup: pre-train first, or reuse that run
        cfg.train.init_from = pretrained_checkpoint(cfg)
    cpu = str(cfg.device) == "cpu" or (str(cfg.device) == "auto" and not torch.cuda.is_available())
    if cpu:
        torch.set_num_threads(int(cfg.threads))
    source = to_dataclass(cfg.source, SourceConfig) if "source" in cfg else SourceConfig()
    store = open_source(source, cfg.data_root, world=to_dataclass(cfg.world, WorldConfig),
                        nuscenes=to_dataclass(cfg.nuscenes, NuScenesConfig) if "nuscenes" in cfg else None,
                        device=str(cfg.device))
    data = to_dataclass(cfg.data, DataConfig)
    seg = to_dataclass(cfg.segmenter, SegmenterConfig) if "segmenter" in cfg else None
    recon = to_dataclass(cfg.recon, ReconConfig) if "recon" in cfg else None
    post = to_dataclass(cfg.post, PostConfig) if "post" in cfg else None
    if cpu and recon is not None and seg is not None and post is not None:
        warn_gpu_recon_on_cpu(cfg, data, store, recon, seg, post)
    trainer = build_trainer(
        store,
        data,
        to_dataclass(cfg.train, TrainConfig),
        to_dataclass(cfg.model, ModelConfig),
        to_dataclass(cfg.assign, AssignConfig),
        seg,
        device=str(cfg.device),
        seed=int(cfg.seed),
        config=OmegaConf.to_container(cfg, resolve=True),
        recon_cfg=recon,
        data_root=cfg.data_root,
        post_cfg=post,
    )
    report = trainer.fit()
    ddp.shutdown(trainer.ctx)
    if trainer.ctx.is_main:
        from mapping.train.summary import run_summary  # noqa: PLC0415

        print(run_summary(report, trainer.log_dir), end="")
    return float(report.evals[-1]["results"][0]["mAP"]) if report.evals else float("nan")


if __name__ == "__main__":
    main()
