"""Reconstruct the road surface of every trip (or trip group) and render each keyframe's BEV.

    python scripts/reconstruct.py recon=cpu                       # single-trip, default world, CPU preset
    python scripts/reconstruct.py recon=cpu recon.multi_trip=true # multi-trip groups
    python scripts/reconstruct.py world=tiny recon=tiny           # any option or override of `world`, `recon`, `segmenter`
    python scripts/reconstruct.py recon=cpu +world_dir=data/worlds/default-24bd57488b55   # an existing world folder

Finished groups are reused; an interrupted group resumes from its checkpoint. On a
synthetic world the renders are scored against the known truth and the summary is
written to <recon folder>/summary-<single|multi>.json with one figure per group.
`+true_poses=true` (synthetic worlds) reconstructs with the true poses instead of the
recorded ones, to measure what multi-trip misalignment costs. `+threads=N` sets torch's CPU threads (default 1: warp's CPU kernels are serial and the
development machine is shared, where torch's own threads only contend).
"""

import json

import hydra
import torch
from omegaconf import DictConfig

from engine.recon.config import ReconConfig
from mapping.configs import register_configs, to_dataclass
from mapping.data.io import atomic_write_json
from mapping.data.simulate import resolve_device, simulate_world
from mapping.data.store import WorldStore
from mapping.data.synthetic import WorldConfig, build_location
from mapping.eval.recon import crop, score_results, true_bev
from mapping.labels.reconstruct import recon_root, reconstruct_world
from mapping.labels.records import StoredBev
from mapping.semantics.segmenters import SegmenterConfig
from mapping.viz.recon import plot_bev_panels

register_configs()


def _figure(store, res, scene, path) -> None:
    token, entry = next(iter(res.keyframes.items()))
    frame = next(f for f in store.trip(res.field.location, entry.trip).frames if f.token == token)
    g = res.render.settings.grid
    truth, z_true = true_bev(scene, frame.ego_to_world_true, g.grid())
    stored = res.bev(token)
    bev = {k: crop(getattr(stored, k), g.pad_px) for k in StoredBev.FIELDS}
    plot_bev_panels([(res.group, bev)], truth, z_true, path, title=f"keyframe {token}")


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    world, seg, rc = (to_dataclass(cfg.world, WorldConfig), to_dataclass(cfg.segmenter, SegmenterConfig),
                      to_dataclass(cfg.recon, ReconConfig))
    device = resolve_device(cfg.device)
    if device == "cpu":
        torch.set_num_threads(int(cfg.get("threads", 1)))
    # +world_dir=PATH: an existing world folder (pinned, or made by another adapter) instead of simulating one
    if cfg.get("world_dir"):
        store = WorldStore.open(cfg.world_dir)
    else:
        store = simulate_world(world, cfg.data_root, device=device)
    true_poses = bool(cfg.get("true_poses", False))
    results = reconstruct_world(store, rc, seg, cfg.data_root, device, true_poses=true_poses)
    root = recon_root(store, rc, seg, cfg.data_root)
    print(f"{len(results)} groups under {root}")
    if "config" not in store.meta:  # not a synthetic world: nothing to score against
        return
    world = to_dataclass(store.meta["config"], WorldConfig)  # the config that made this world
    scenes = {}

    def scene(name):
        if name not in scenes:
            scenes[name] = build_location(world, [loc.name for loc in store.locations()].index(name))
        return scenes[name]

    summary = score_results(store, results, scene)
    kind = ("multi" if rc.multi_trip else "single") + ("-true-poses" if true_poses else "")
    for res in results:
        _figure(store, res, scene(res.field.location), root / "figures" / f"{res.group}.png")
    atomic_write_json(root / f"summary-{kind}.json", {"recon": rc, "segmenter": seg, **summary})
    for name, s in {**summary["groups"], **{f"[{k}]": v for k, v in summary["splits"].items()}}.items():
        iou = " ".join(f"{k}={v:.3f}" for k, v in s["iou"].items())
        z = s.get("z", {})
        print(f"{name}: mIoU {s['miou']:.3f} (chance {s['chance_miou']:.3f}) {iou} | coverage {s['coverage_mean']:.3f} "
              f"| z mean abs {z.get('mean_abs_m', float('nan')):.3f} m")
    print(json.dumps({k: v["stats"] for k, v in summary["groups"].items()}, indent=1))


if __name__ == "__main__":
    main()
