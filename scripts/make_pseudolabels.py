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

import time
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from engine.recon.config import ReconConfig
from mapping.configs import register_configs, to_dataclass
from mapping.data.nuscenes import NuScenesConfig
from mapping.data.source import SourceConfig
from mapping.data.synthetic.config import WorldConfig
from mapping.labels.pipeline import LabelsConfig
from mapping.labels.post import PostConfig
from mapping.labels.records import LabelEval
from mapping.semantics.segmenters import SegmenterConfig

register_configs()
LABEL_EVAL_FILE = "label_eval.json"


def source_config(cfg: DictConfig) -> SourceConfig:
    """The `source` group (synthetic when a config composed without it)."""
    return to_dataclass(cfg.source, SourceConfig) if "source" in cfg else SourceConfig()


def generate(cfg: DictConfig, out_dir: str | Path | None = None, overrides=()) -> LabelEval | None:
    """Build (or reuse) the store of cfg and score it; write label_eval.json into out_dir.

    Returns the report, or None for a shard that leaves the store unfinished.
    """
    t0 = time.perf_counter()
    from mapping.data.io import atomic_write_json  # noqa: PLC0415 (heavy imports)
    from mapping.data.simulate import resolve_device  # noqa: PLC0415
    from mapping.data.source import open_source  # noqa: PLC0415
    from mapping.labels.pipeline import label_eval, make_pseudolabels  # noqa: PLC0415

    OmegaConf.resolve(cfg)
    device = resolve_device(str(cfg.device))
    if device == "cpu":  # warp's CPU kernels are serial; on a shared machine torch's own threads only contend
        import torch  # noqa: PLC0415

        torch.set_num_threads(int(cfg.threads))
    store = open_source(source_config(cfg), cfg.data_root, world=to_dataclass(cfg.world, WorldConfig),
                        nuscenes=to_dataclass(cfg.nuscenes, NuScenesConfig) if "nuscenes" in cfg else None, device=device)
    post = to_dataclass(cfg.post, PostConfig) if "post" in cfg else PostConfig()
    labels = make_pseudolabels(
        store, to_dataclass(cfg.recon, ReconConfig), to_dataclass(cfg.segmenter, SegmenterConfig), post,
        cfg.data_root, to_dataclass(cfg.labels, LabelsConfig), device=device,
    )
    if labels is None:
        print("shard done; other shards are still running")
        return None
    report = label_eval(labels, store, overrides, wall_s=time.perf_counter() - t0)
    cov = report.ap["all"].coverage
    print(f"label store {labels.root}: {cov.n} keyframes, mean coverage {cov.mean or 0.0:.3f}; "
          f"{report.timings.wall_s:.1f} s in this run")
    print(report.markdown)
    if out_dir is not None:
        atomic_write_json(Path(out_dir) / LABEL_EVAL_FILE, report.to_json())
        print(f"wrote {Path(out_dir) / LABEL_EVAL_FILE}")
    return report


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig  # noqa: PLC0415

    hc = HydraConfig.get()
    generate(cfg, hc.runtime.output_dir, list(hc.overrides.task))


if __name__ == "__main__":
    main()
