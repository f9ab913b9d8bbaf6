"""Generate pseudo-labels: simulate -> segment -> reconstruct -> BEV -> post-process -> label store.

    python scripts/make_pseudolabels.py                       # single-trip labels of the default world
    python scripts/make_pseudolabels.py recon.multi_trip=true # multi-trip labels
    python scripts/make_pseudolabels.py recon=cpu             # the CPU preset (10 cm surfels)
    python scripts/make_pseudolabels.py -m hydra/launcher=joblib labels.num_shards=2 labels.shard=0,1
    python scripts/make_pseudolabels.py -m +sweep=s1 recon=cpu   # Tab. S1 (conf/sweep/s1.yaml)
    python scripts/make_pseudolabels.py device=cuda labels=gpu    # a GPU: groups in flight, post-processing workers
    python scripts/make_pseudolabels.py source=nuscenes nuscenes.dataroot=/data/nuscenes \
        nuscenes.train_scenes=geo_train.txt nuscenes.val_scenes=geo_val.txt segmenter=mask2former segmenter.model=...
                                                              # a nuScenes dataset (README, conf/source/nuscenes.yaml)

Every stage is cached under data_root; a rerun resumes. A new recon.bev_resolution only
re-renders the BEVs from the stored surfel fields, a new post config only re-runs the
post-processing. The process that completes the store prints the pseudo-labels' Chamfer
AP against the GT (full range and observed area) and writes `label_eval.json` into its
Hydra run directory (atomically): the record mapping.labels.records.LabelEval (AP per split,
coverage and stage times per keyframe and group, and wall_s, this process's elapsed time).

Timings are those recorded when each stage ran (a cached stage keeps its first run's
seconds; segment_s is ~0 for a group whose trips an earlier run had segmented); wall
clock, except the post_cpu_* process CPU times. `threads=N` sets torch's CPU threads
(default 1, as scripts/reconstruct.py). A shard that leaves the store unfinished
writes no label_eval.json.
"""

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from mapping.configs import register_configs
from mapping.labels.api import LABEL_EVAL_FILE, make_labels  # noqa: F401 (LABEL_EVAL_FILE: the file it writes)
from mapping.run_config import RunConfig

register_configs()


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    make_labels(RunConfig.from_hydra(cfg, hc.runtime.choices), hc.runtime.output_dir, list(hc.overrides.task))


if __name__ == "__main__":
    main()
