"""MapTRv2-style info files: pseudo-labels (train split) and map-expansion GT (val split).

    python scripts/export_maptr.py source=nuscenes +maptr=default \
        nuscenes.dataroot=/data/nuscenes nuscenes.train_scenes=lists/train.txt nuscenes.val_scenes=lists/val.txt \
        maptr.label_store=auto maptr.out_dir=/data/maptr [recon.multi_trip=true segmenter=... (as for the labels)]

writes <out_dir>/nuscenes_map_infos_temporal_{train,val}.pkl and <out_dir>/pseudo_masks/.
maptr.label_store: a label store folder, or auto: the store scripts/make_pseudolabels.py makes
with the same source / nuscenes / recon / segmenter / post settings (it must be complete).
Its keys are nuScenes sample tokens, the info files' tokens; train samples without a label
are an error (maptr.allow_missing=true exports the labelled ones). `+nuscenes=default` in
place of `source=nuscenes` works for an explicit store folder.
"""

from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from mapping.configs import register_configs, to_dataclass
from mapping.data.nuscenes.adapter import NuScenesConfig
from mapping.labels.export_maptr import MaptrExportConfig, export_gt, export_pseudo_labels, maptr_infos
from mapping.labels.store import LabelStore

register_configs()
AUTO = "auto"


def label_store(cfg: DictConfig, mx: MaptrExportConfig, store) -> Path:
    """The label store folder maptr.label_store names (auto: the pipeline's folder for this run's configs)."""
    if mx.label_store != AUTO:
        return Path(mx.label_store)
    from engine.recon.config import ReconConfig  # noqa: PLC0415 (heavy: the reconstruction stack)
    from mapping.labels.pipeline import label_store_root  # noqa: PLC0415
    from mapping.labels.post import PostConfig  # noqa: PLC0415
    from mapping.semantics.segmenters import SegmenterConfig  # noqa: PLC0415

    root = label_store_root(store, to_dataclass(cfg.recon, ReconConfig), to_dataclass(cfg.segmenter, SegmenterConfig),
                            to_dataclass(cfg.post, PostConfig), cfg.data_root)  # fmt: skip
    print(f"maptr.label_store=auto: {root}")
    return root


def check_groups(cfg: DictConfig) -> None:
    """ValueError naming what is missing when the config lacks the nuscenes or maptr group (before interpolating)."""
    if "nuscenes" not in cfg:
        source = OmegaConf.select(cfg, "source.kind", default="synthetic")
        raise ValueError(f"scripts/export_maptr.py exports a nuScenes dataset and needs source=nuscenes (or "
                         f"+nuscenes=default with an explicit maptr.label_store); this config has source={source}")
    if "maptr" not in cfg:
        raise ValueError("scripts/export_maptr.py needs the maptr group: add +maptr=default maptr.label_store=... "
                         "maptr.out_dir=...")


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from mapping.data.nuscenes.store import NuScenesStore  # noqa: PLC0415 (needs the devkit extra)

    check_groups(cfg)
    OmegaConf.resolve(cfg)
    ns, mx = to_dataclass(cfg.nuscenes, NuScenesConfig), to_dataclass(cfg.maptr, MaptrExportConfig)
    store = NuScenesStore.open(ns, cfg.data_root)
    adapter = store.adapter
    train = maptr_infos(adapter, adapter.scene_names("train"), mx, with_gt=False)
    labels = LabelStore.open(label_store(cfg, mx, store))
    labels.check_data(store.provenance, "maptr.label_store")  # a store of another dataset or scene set
    path = export_pseudo_labels(mx.out_dir, "train", train, labels, mx, {"version": ns.version})
    kept = sum(i["token"] in labels and labels.coverage[i["token"]] >= mx.min_coverage for i in train)
    print(f"{path}: pseudo-labels of {kept} of the {len(train)} samples of {len(adapter.scene_names('train'))} train "
          f"scenes (coverage >= maptr.min_coverage = {mx.min_coverage})")
    val = adapter.scene_names("val")
    if val:
        print(f"{export_gt(mx.out_dir, 'val', adapter, val, mx)}: GT of {len(val)} val scenes")


if __name__ == "__main__":
    main()
