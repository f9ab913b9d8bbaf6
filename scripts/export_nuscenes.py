"""Export the synthetic world (simulated first if needed) as a nuScenes-format dataset.

    python scripts/export_nuscenes.py world=tiny                    # -> <data_root>/nuscenes-synthetic/<world>
    python scripts/export_nuscenes.py world=default +out=/tmp/nusc

The result opens with nuscenes-devkit (NuScenes(version='v1.0-trainval', dataroot=...))
and with the project's adapter (+nuscenes=default nuscenes.dataroot=...
nuscenes.train_scenes=<out>/splits/train.txt); labels/ holds the renderer's fine labels
for segmenter=label_dir.
"""

from pathlib import Path

import hydra
from omegaconf import DictConfig

from mapping.configs import register_configs, to_dataclass
from mapping.data.nuscenes.export import export_world
from mapping.data.simulate import simulate_world, world_dir
from mapping.data.synthetic import WorldConfig

register_configs()


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    world = to_dataclass(cfg.world, WorldConfig)
    store = simulate_world(world, cfg.data_root, device=cfg.device)
    out = Path(cfg.get("out") or Path(cfg.data_root) / "nuscenes-synthetic" / world_dir(world, cfg.data_root).name)
    manifest = export_world(store, out)
    print(f"{out}: {len(manifest['scenes'])} scenes, {len(manifest['samples'])} samples, maps {manifest['maps']}")


if __name__ == "__main__":
    main()
