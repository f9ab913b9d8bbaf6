"""Build the synthetic world (default: conf/world/default.yaml) under the data root.

    python scripts/simulate.py                 # default world
    python scripts/simulate.py world=tiny      # any option or override of group `world`
"""

import hydra
from omegaconf import DictConfig

from mapping.configs import register_configs, to_dataclass
from mapping.data.simulate import simulate_world, world_dir
from mapping.data.synthetic import WorldConfig

register_configs()


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    world = to_dataclass(cfg.world, WorldConfig)
    store = simulate_world(world, cfg.data_root, device=cfg.device)
    locs = store.locations()
    n_trips = sum(len(loc.trips) for loc in locs)
    n_key = len(store.samples())
    print(f"world {world_dir(world, cfg.data_root)}: {len(locs)} locations, {n_trips} trips, {n_key} keyframes")


if __name__ == "__main__":
    main()
