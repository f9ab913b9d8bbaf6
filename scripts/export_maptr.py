"""MapTRv2-style info files: pseudo-labels (train split) and map-expansion GT (val split).

    python scripts/export_maptr.py +nuscenes=default +maptr=default \
        nuscenes.dataroot=/data/nuscenes nuscenes.train_scenes=lists/train.txt nuscenes.val_scenes=lists/val.txt \
        maptr.label_store=/data/labels/<store> maptr.out_dir=/data/maptr

writes <out_dir>/nuscenes_map_infos_temporal_{train,val}.pkl and <out_dir>/pseudo_masks/.
"""

import hydra
from omegaconf import DictConfig

from mapping.configs import register_configs, to_dataclass
from mapping.data.nuscenes import NuScenesAdapter, NuScenesConfig
from mapping.labels.export_maptr import MaptrExportConfig, export_gt, export_pseudo_labels, maptr_infos
from mapping.labels.store import LabelStore

register_configs()


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    ns, mx = to_dataclass(cfg.nuscenes, NuScenesConfig), to_dataclass(cfg.maptr, MaptrExportConfig)
    adapter = NuScenesAdapter(ns)
    train = maptr_infos(adapter, adapter.scene_names("train"), mx, with_gt=False)
    path = export_pseudo_labels(mx.out_dir, "train", train, LabelStore.open(mx.label_store), mx, {"version": ns.version})
    print(f"{path}: pseudo-labels of {len(adapter.scene_names('train'))} train scenes")
    val = adapter.scene_names("val")
    if val:
        print(f"{export_gt(mx.out_dir, 'val', adapter, val, mx)}: GT of {len(val)} val scenes")


if __name__ == "__main__":
    main()
