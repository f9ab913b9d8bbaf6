"""Train the online map model (Hydra entry point).

    python scripts/train.py +exp=gt              # MapTRv2 on the world's GT map
    python scripts/train.py +exp=naive_single    # naive training on single-trip pseudo-labels (tau_m 0.5)
    python scripts/train.py +exp=naive_multi     # ... on multi-trip pseudo-labels
    torchrun --nproc_per_node 8 scripts/train.py +exp=gt model=r50 train.batch_size=4

The world is simulated on first use (cached under data_root); logs, checkpoints and the
report go to train.log_dir. Everything else lives in mapping.train.

On a CPU, `+threads=N` sets torch's intra-op threads (default 1, as scripts/reconstruct.py):
on a shared machine a second thread waits at every op for a core another job holds, which
made the tiny model's step ~15x slower (12 s instead of 0.75 s) on the 2-core dev machine.
"""

from __future__ import annotations

import logging

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from engine.recon.config import ReconConfig
from mapping.configs import register_configs, to_dataclass
from mapping.data.synthetic.config import WorldConfig
from mapping.model.config import ModelConfig
from mapping.semantics.segmenters import SegmenterConfig
from mapping.train.assign import AssignConfig
from mapping.train.config import DataConfig, TrainConfig

register_configs()


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    from mapping.data.simulate import simulate_world  # noqa: PLC0415 (heavy: warp, simulator)
    from mapping.train import ddp  # noqa: PLC0415
    from mapping.train.run import build_trainer  # noqa: PLC0415

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    OmegaConf.resolve(cfg)  # groups refer to root keys (data_root): resolve before splitting them
    cpu = str(cfg.device) == "cpu" or (str(cfg.device) == "auto" and not torch.cuda.is_available())
    if cpu:
        torch.set_num_threads(int(cfg.get("threads", 1)))
    store = simulate_world(to_dataclass(cfg.world, WorldConfig), cfg.data_root, device=str(cfg.device))
    trainer = build_trainer(
        store.root,
        to_dataclass(cfg.data, DataConfig),
        to_dataclass(cfg.train, TrainConfig),
        to_dataclass(cfg.model, ModelConfig),
        to_dataclass(cfg.assign, AssignConfig),
        to_dataclass(cfg.segmenter, SegmenterConfig) if "segmenter" in cfg else None,
        device=str(cfg.device),
        seed=int(cfg.seed),
        config=OmegaConf.to_container(cfg, resolve=True),
        recon_cfg=to_dataclass(cfg.recon, ReconConfig) if "recon" in cfg else None,
        data_root=cfg.data_root,
    )
    report = trainer.fit()
    ddp.shutdown(trainer.ctx)
    if trainer.ctx.is_main and report.evals:
        print(report.evals[-1]["markdown"], end="")
    return float(report.evals[-1]["results"][0]["mAP"]) if report.evals else float("nan")


if __name__ == "__main__":
    main()
