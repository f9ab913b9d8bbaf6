"""Generate pseudo-labels: simulate -> segment -> reconstruct -> BEV -> post-process -> label store.

    python scripts/make_pseudolabels.py                       # single-trip labels of the default world
    python scripts/make_pseudolabels.py recon.multi_trip=true # multi-trip labels
    python scripts/make_pseudolabels.py -m hydra/launcher=joblib labels.num_shards=2 labels.shard=0,1

Every stage is cached under data_root; a rerun resumes. The process that completes the
store prints the pseudo-labels' Chamfer AP against the GT (full range and observed area).
"""

import hydra
from omegaconf import DictConfig, OmegaConf

from engine.recon.config import ReconConfig
from mapping.configs import register_configs, to_dataclass
from mapping.data.synthetic.config import WorldConfig
from mapping.labels.pipeline import LabelsConfig
from mapping.labels.post import PostConfig
from mapping.semantics.segmenters import SegmenterConfig

register_configs()


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from mapping.data.simulate import resolve_device, simulate_world  # noqa: PLC0415 (heavy imports)
    from mapping.eval.chamfer_ap import markdown_table  # noqa: PLC0415
    from mapping.labels.pipeline import evaluate_label_store, make_pseudolabels  # noqa: PLC0415

    OmegaConf.resolve(cfg)
    device = resolve_device(str(cfg.device))
    store = simulate_world(to_dataclass(cfg.world, WorldConfig), cfg.data_root, device=device)
    post = to_dataclass(cfg.post, PostConfig) if "post" in cfg else PostConfig()
    labels = make_pseudolabels(
        store, to_dataclass(cfg.recon, ReconConfig), to_dataclass(cfg.segmenter, SegmenterConfig), post,
        cfg.data_root, to_dataclass(cfg.labels, LabelsConfig), device=device,
    )
    if labels is None:
        print("shard done; other shards are still running")
        return
    ev = evaluate_label_store(labels, store)
    cov = sorted(ev["coverage"].values())
    print(f"label store {labels.root}: {len(cov)} keyframes, mean coverage {sum(cov) / max(len(cov), 1):.3f}")
    print(markdown_table([ev["full"], ev["observed"]]))


if __name__ == "__main__":
    main()
