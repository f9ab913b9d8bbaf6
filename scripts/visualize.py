"""Draw a keyframe of a simulated world: camera mosaic (RGB over labels) and BEV GT plot, to PNG.

    python scripts/visualize.py                       # first keyframe of the default world
    python scripts/visualize.py world=tiny +sample=3 +out=frame.png
"""

from pathlib import Path

import hydra
import matplotlib.pyplot as plt
import numpy as np
from omegaconf import DictConfig

from mapping.configs import register_configs, to_dataclass
from mapping.conventions import BEV
from mapping.data.io import read_image
from mapping.data.simulate import simulate_world
from mapping.data.synthetic import WorldConfig, build_location, world_bev_labels
from mapping.viz.plots import camera_mosaic, colorize_fine, colorize_road, plot_bev, save_figure

register_configs()


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    world = to_dataclass(cfg.world, WorldConfig)
    store = simulate_world(world, cfg.data_root, device=cfg.device)
    samples = store.samples()
    index = int(cfg.get("sample", 0))
    if not 0 <= index < len(samples):
        raise ValueError(f"sample: must be in [0, {len(samples)}), got {index}")
    s = samples[index]
    trip = store.trip(s.location, s.trip)
    frame = next(f for f in trip.frames if f.token == s.token)
    rgb = camera_mosaic({c: read_image(store.path(p), rgb=True) for c, p in frame.images.items()})
    lab = camera_mosaic({c: colorize_fine(read_image(store.path(p), rgb=False)) for c, p in frame.labels.items()})
    loc = build_location(world, next(i for i, l in enumerate(store.locations()) if l.name == s.location))
    bev = colorize_road(world_bev_labels(loc, frame.ego_to_world_true, BEV.with_resolution(0.1)))

    fig = plt.figure(figsize=(14, 6.5))
    ax = fig.add_axes([0.0, 0.0, 0.66, 1.0])
    ax.imshow(np.concatenate([rgb, lab], axis=0))
    ax.set_axis_off()
    ax.set_title(f"{s.token} ({trip.time_of_day}): RGB above, road classes of the true labels below", fontsize=9)
    plot_bev(fig.add_axes([0.7, 0.05, 0.28, 0.9]), s.map_ego, bev, title="GT in the ego frame over true BEV classes")
    out = Path(cfg.get("out", f"{s.token}.png"))
    save_figure(fig, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
