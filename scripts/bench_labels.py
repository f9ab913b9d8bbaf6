"""Whole-world pseudo-label time: single-trip and multi-trip labels of one world, and the former path.

Composes the project's config with the Hydra overrides given after the options (the world,
device, recon and labels groups: e.g. `world=bench device=cuda labels=gpu`), simulates the
world if it is missing (timed apart), loads every kernel module on a toy scene (warm_up), then
in one process:
- the labels of every group, single-trip then multi-trip, as scripts/make_pseudolabels.py makes
  them (mapping.labels.pipeline.make_pseudolabels with the composed recon and labels configs;
  fresh caches under <data_root>/bench_labels/<run>/), each wall-clocked, and with --eval scored
  (Tab. 1 AP, timed apart: minutes on a big world's thousands of keyframes);
- the former path as the baseline: recon.engine.fused=false and labels stages in turn
  (labels.concurrent_groups=1, post_workers=0, io_workers=0), on the first --baseline-groups
  single-trip groups only (shard 0 of ceil(groups / n): the same code path), and its whole-world
  single-trip time extrapolated from their mean (marked as an estimate).
The labels are the same function either way (the engines agree up to float rounding), so the
baseline's AP is not recomputed. A short table is printed last; --out writes the JSON.

Usage: PYTHONPATH=. python scripts/bench_labels.py --out bench_labels.json -- world=bench device=cuda labels=gpu
       PYTHONPATH=. python scripts/bench_labels.py --baseline-groups 1 -- world=tiny recon=tiny device=cpu
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import shutil
from pathlib import Path

from hydra import compose, initialize_config_dir

from benchmarks.harness import Stopwatch, device_name, write_json
from engine.recon.config import ReconConfig, StepEngine
from mapping.configs import register_configs, to_dataclass
from mapping.data.simulate import resolve_device, simulate_world
from mapping.data.synthetic.config import WorldConfig
from mapping.labels.pipeline import LabelsConfig, group_markers, label_eval, make_pseudolabels
from mapping.labels.post import PostConfig
from mapping.labels.reconstruct import plan_groups
from mapping.labels.records import GroupTiming
from mapping.semantics.segmenters import SegmenterConfig

CONF = Path(__file__).resolve().parents[1] / "conf"
TARGET_S = 240.0  # issue 21: a bench world's single- and multi-trip labels on one H100


def warm_up(recon: ReconConfig, device: str) -> float:
    """Load every kernel module the runs use (warp compiles or loads a module at its first launch) on a toy
    scene, so that neither timed run pays it: a few steps of both engines and a BEV render."""
    import numpy as np

    from benchmarks.road import synthetic_road
    from engine.recon.bev import render_bev
    from engine.recon.optimize import make_reconstruction
    from mapping.labels.reconstruct import bev_grid

    with Stopwatch(device) as sw:
        road = synthetic_road(length=6.0, spacing=0.25, width=64, height=18, frame_step=3.0, device=device)
        for engine in (recon.engine, StepEngine(fused=False)):
            cfg = dataclasses.replace(recon, spacing=0.25, engine=engine, epochs=1)
            r = make_reconstruction(road.poses, road.views, cfg, road.lidar_points, grid=road.grid)
            for k in range(min(r.total_steps, recon.engine.graph_warmup + 2)):
                r.step(r.order(0)[k])
        grid, pad = bev_grid(recon)
        pose = np.eye(4)
        render_bev(r.model, pose, grid.padded(pad), pad)
    return sw.seconds


def _labels(store, recon, seg, post, root: Path, labels: LabelsConfig, device: str) -> tuple[float, object]:
    with Stopwatch(device) as sw:
        out = make_pseudolabels(store, recon, seg, post, root, labels, device=device, progress=False)
    return sw.seconds, out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("overrides", nargs="*", help="Hydra overrides (world=..., device=..., labels=..., recon...)")
    ap.add_argument("--baseline-groups", type=int, default=4, help="single-trip groups of the former path (0: skip)")
    ap.add_argument("--keep", action="store_true", help="keep the label runs' caches (default: removed at the end)")
    ap.add_argument("--eval", action="store_true", help="also score each store (Tab. 1 AP against the GT)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=list(args.overrides))
    device = resolve_device(str(cfg.device))
    if device == "cpu":
        import torch

        torch.set_num_threads(1)  # warp's CPU kernels are serial (as make_pseudolabels.py)
    data_root = Path(cfg.data_root)
    recon = to_dataclass(cfg.recon, ReconConfig)
    seg = to_dataclass(cfg.segmenter, SegmenterConfig)
    post = to_dataclass(cfg.post, PostConfig)
    labels = to_dataclass(cfg.labels, LabelsConfig)
    with Stopwatch(device) as simulated:
        store = simulate_world(to_dataclass(cfg.world, WorldConfig), data_root, device=device, progress=False)
    res = {"device": device_name(device), "overrides": list(args.overrides), "world": str(store.root),
           "simulate_s": simulated.seconds, "labels_config": dataclasses.asdict(labels),
           "engine": dataclasses.asdict(recon.engine), "runs": {}}
    res["warm_up_s"] = warm_up(recon, device)
    print(f"{Path(res['world']).name}: simulated in {res['simulate_s']:.1f} s, kernels loaded in "
          f"{res['warm_up_s']:.1f} s", flush=True)
    runs = data_root / "bench_labels"
    shutil.rmtree(runs, ignore_errors=True)  # fresh caches: every stage runs
    for mode in ("single", "multi"):
        rc = dataclasses.replace(recon, multi_trip=mode == "multi")
        wall, store_labels = _labels(store, rc, seg, post, runs / "new", labels, device)
        groups = [GroupTiming.of(m) for m in group_markers(store_labels)]
        res["runs"][mode] = {
            "wall_s": wall, "groups": len(groups), "keyframes": len(store_labels.tokens),
            "views": sum(g.num_views or 0 for g in groups), "steps": sum(g.optimise_steps or 0 for g in groups),
            "coverage_mean": sum(store_labels.coverage.values()) / max(len(store_labels.coverage), 1),
            "stage_sums_s": {k: sum(getattr(g, k) or 0.0 for g in groups)
                             for k in ("segment_s", "load_s", "optimise_s", "bev_s", "post_s")}}
        if args.eval:
            with Stopwatch() as evaluated:
                ev = label_eval(store_labels, store, args.overrides, wall_s=wall)
            res["runs"][mode]["eval_s"] = evaluated.seconds
            res["runs"][mode]["ap"] = {s: {"full": a.full["mAP"], "observed": a.observed["mAP"]}
                                       for s, a in ev.ap.items()}
        res["runs"][mode]["views_per_s"] = res["runs"][mode]["steps"] / wall
        print(f"{mode}-trip labels: {wall:.1f} s ({len(groups)} groups, {res['runs'][mode]['steps']} steps)", flush=True)
        write_json(args.out, res)  # so far: a run cut short by a time limit still leaves these numbers
    res["labels_wall_s"] = sum(r["wall_s"] for r in res["runs"].values())
    n = args.baseline_groups
    if n:
        former = dataclasses.replace(recon, multi_trip=False, engine=StepEngine(fused=False))
        total = len(plan_groups(store, former))
        shards = math.ceil(total / min(n, total))
        one_by_one = LabelsConfig(shard=0, num_shards=shards)
        wall, _ = _labels(store, former, seg, post, runs / "former", one_by_one, device)
        done = len(range(0, total, shards))
        res["baseline"] = {"groups": done, "of": total, "wall_s": wall, "per_group_s": wall / done,
                           "single_trip_estimate_s": wall / done * total}
        new = res["runs"]["single"]
        res["baseline"]["speedup_single_trip_estimate"] = res["baseline"]["single_trip_estimate_s"] / new["wall_s"]
        print(f"former path: {wall:.1f} s for {done} of {total} single-trip groups", flush=True)
    if not args.keep:
        shutil.rmtree(runs, ignore_errors=True)
    write_json(args.out, res)
    print(f"\n{Path(res['world']).name} on {res['device']} (simulated in {res['simulate_s']:.1f} s, kernels loaded in "
          f"{res['warm_up_s']:.1f} s; "
          f"labels {labels}; engine {recon.engine})")
    print("run | groups | keyframes | steps (views) | wall s | views/s | AP all full / observed (eval s)")
    for mode, r in res["runs"].items():
        ap = (f"{100 * r['ap']['all']['full']:.1f} / {100 * r['ap']['all']['observed']:.1f} ({r['eval_s']:.0f} s)"
              if "ap" in r else "- (--eval)")
        print(f"{mode}-trip | {r['groups']} | {r['keyframes']} | {r['steps']} | {r['wall_s']:.1f} | "
              f"{r['views_per_s']:.0f} | {ap}")
    if "baseline" in res:
        b = res["baseline"]
        print(f"former path, {b['groups']} of {b['of']} single-trip groups: {b['wall_s']:.1f} s "
              f"({b['per_group_s']:.1f} s a group; whole single-trip world ~{b['single_trip_estimate_s']:.0f} s, "
              f"estimate) -> {b['speedup_single_trip_estimate']:.1f}x")
    print(f"single + multi-trip labels: {res['labels_wall_s']:.1f} s (target <= {TARGET_S:.0f} s on one H100)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
