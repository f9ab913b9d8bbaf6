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
logs, checkpoints and the report go to train.log_dir. Everything else lives in the library:
this script converts the composed config once (mapping.run_config.RunConfig) and calls
mapping.train.api.train, as the report's runs do.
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

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from mapping.configs import register_configs
from mapping.run_config import RunConfig

register_configs()


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    from mapping.train.api import final_map, train  # noqa: PLC0415 (heavy: warp, simulator)

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    hc = HydraConfig.get()
    run = RunConfig.from_hydra(cfg, hc.runtime.choices)
    report = train(run, list(hc.overrides.task))
    if os.environ.get("RANK", "0") == "0":
        from mapping.train.summary import run_summary  # noqa: PLC0415

        print(run_summary(report, run.train.log_dir), end="")
    return final_map(report)


if __name__ == "__main__":
    main()
