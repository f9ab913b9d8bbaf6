"""Benchmark of the surfel optimisation: iterations per second and where a step's time goes.

Scenes:
- synthetic (default): benchmarks.road's procedural road, images rendered from a
  truth field; needs only warp, torch, numpy and scipy (the GPU bundle). Reference scale:
  307 m, 5 cm surfels (~1.8 M), 800 x 225 px, six cameras every 0.7 m (~2600 views).
  `--small` shrinks it for a CPU (60 m, 10 cm, 200 x 56 px).
- a simulated world on disk: `--world data/worlds/default-<hash> --preset conf/recon/cpu.yaml`
  reconstructs its first trip (or `--trip`), with segmentations from the cache under
  `--data-root` (needs the project's CPU dependencies: OpenCV, OmegaConf/Hydra).

Reported (medians over windows of steps, device synchronised around each window, after
warm-up): it/s of the full step (cull + render + losses + backward + Adam); a breakdown
measured on separate synchronised calls (cull, forward = cull + render + losses, backward,
Adam + bookkeeping); visible (culled) surfels per view; peak memory; and ratios against
the render-only forward + backward of the same views (measured here) and the reference's
anchor of 36 it/s (A100, 1.8 M surfels; the target on an H100 is >= 4x, 144 it/s).
The step is the one engine.recon.optimize runs (Reconstruction.step).

`--baseline KEY=VALUE ...` (and/or `--baseline-exact-cull`) measures a second config in the
same process on the same views and prints the speed-up.

Usage: PYTHONPATH=. python scripts/bench_recon.py --device cuda --out bench_recon_cuda.json \\
           --baseline near=0.1 --baseline far=60.0 --baseline-exact-cull
       PYTHONPATH=. python scripts/bench_recon.py --device cpu --small
       PYTHONPATH=. python scripts/bench_recon.py --device cpu --world data/worlds/default-24bd57488b55 \\
           --preset conf/recon/cpu.yaml
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import time

import numpy as np
import torch

from engine.kernels.surfel_raster import render_surfels
from engine.recon.config import ReconConfig
from engine.recon.optimize import Reconstruction, make_reconstruction
from benchmarks.road import synthetic_road
from engine.recon.views import cull_view

REFERENCE_IT_S = 36.0  # reference implementation, A100, 1.8 M surfels (REFERENCE.md)
FULL = dict(length=307.0, spacing=0.05, width=800, height=225, frame_step=0.7)
SMALL = dict(length=60.0, spacing=0.1, width=200, height=56, frame_step=0.7)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def parse_overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        if not key or not value:
            raise SystemExit(f"--set expects key=value, got {item!r}")
        out[key] = json.loads(value) if value[0] in "[{0123456789-tfn" else value
    return out


def synthetic_recon(args, device):
    """(build(overrides, static_cull) -> Reconstruction over one shared scene, scene info)."""
    scale = SMALL if args.small else FULL
    cfg = dataclasses.replace(ReconConfig(spacing=scale["spacing"]), **parse_overrides(args.set))
    t0 = time.perf_counter()
    road = synthetic_road(scale["length"], cfg.spacing, cfg.radius, scale["width"], scale["height"],
                          scale["frame_step"], device, seed=0, cull=(cfg.cull_ahead, cfg.cull_behind, cfg.cull_width))

    def build(overrides: dict, static_cull):
        c = dataclasses.replace(cfg, **overrides)
        return make_reconstruction(road.poses, road.views, c, road.lidar_points, grid=road.grid,
                                   static_cull=static_cull)

    return build, {"scene": "synthetic-small" if args.small else "synthetic-reference", **scale,
                   "build_s": time.perf_counter() - t0}


def world_recon(args, device):
    from omegaconf import OmegaConf

    from mapping.configs import to_dataclass
    from mapping.data.store import WorldStore
    from mapping.labels.reconstruct import _local, load_lidar, load_views, plan_groups
    from mapping.labels.segment_cache import segment_trip
    from mapping.semantics.segmenters import SegmenterConfig

    node = OmegaConf.load(args.preset) if args.preset else OmegaConf.create({})
    node = OmegaConf.merge({k: v for k, v in node.items() if k != "defaults"}, parse_overrides(args.set))
    cfg = to_dataclass(node, ReconConfig)
    store = WorldStore.open(args.world)
    groups = plan_groups(store, cfg)
    group = next((g for g in groups if g.name == args.trip), None) if args.trip else groups[0]
    if group is None:
        raise SystemExit(f"--trip {args.trip!r} is not a group of {args.world}; groups: {[g.name for g in groups]}")
    trips = [store.trip(group.location, t) for t in group.trips]
    seg = [segment_trip(store, t, SegmenterConfig(), cfg, args.data_root) for t in trips]
    origin = np.concatenate([t.positions() for t in trips]).mean(0)
    views = load_views(store, trips, seg, origin, device)
    poses = np.concatenate([_local(np.stack([f.ego_to_world for f in t.frames]), origin) for t in trips])
    lidar = load_lidar(store, trips, origin)

    def build(overrides: dict, static_cull):
        return make_reconstruction(poses, views, dataclasses.replace(cfg, **overrides), lidar, static_cull=static_cull)

    return build, {"scene": f"{store.root.name}/{group.name}", "preset": args.preset,
                   "width": views.width, "height": views.height}


def timed_windows(fn, device, windows: int, per_window: int) -> list[float]:
    """Seconds per call, one value per window of per_window calls."""
    out = []
    for _ in range(windows):
        sync(device)
        t0 = time.perf_counter()
        for _ in range(per_window):
            fn()
        sync(device)
        out.append((time.perf_counter() - t0) / per_window)
    return out


def breakdown(recon: Reconstruction, device, order: list[int]) -> dict:
    """Median ms of cull, forward (cull + render + losses), backward and Adam over the views in `order`."""
    c, t = recon.cfg, {"cull": [], "forward": [], "backward": [], "adam": []}
    for i in order:
        sync(device)
        t0 = time.perf_counter()
        cull_view(recon.model.xy, recon.views, i, c.cull_ahead, c.cull_behind, c.cull_width)
        sync(device)
        t1 = time.perf_counter()
        total, _ = recon.view_losses(i)
        sync(device)
        t2 = time.perf_counter()
        total.backward()
        sync(device)
        t3 = time.perf_counter()
        recon.optimizer.step()
        recon.optimizer.zero_grad(set_to_none=True)
        sync(device)
        t4 = time.perf_counter()
        for k, v in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            t[k].append(v)
    return {k: 1e3 * statistics.median(v) for k, v in t.items()}


def render_only(recon: Reconstruction, i: int) -> None:
    c, m = recon.cfg, recon.model
    idx = cull_view(m.xy, recon.views, i, c.cull_ahead, c.cull_behind, c.cull_width)
    inputs = [t.detach().requires_grad_(True) for t in m.render_inputs(idx)]
    out = render_surfels(*inputs, recon.views.camera(i, c.near, c.far))
    (out.features.sum() + out.depth.sum() + out.alpha.sum()).backward()


def measure(recon: Reconstruction, device, steps: int, warmup: int) -> dict:
    v, cfg = recon.views, recon.cfg
    order = np.random.default_rng(0).permutation(v.num_views).tolist()
    pick = iter(order * (1 + (warmup + 2 * steps + 40) // v.num_views))
    culled = [len(cull_view(recon.model.xy, v, i, cfg.cull_ahead, cfg.cull_behind, cfg.cull_width)) for i in order[:20]]
    for _ in range(warmup):
        recon.step(next(pick))
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    windows = 5
    per = max(1, steps // windows)
    step_s = timed_windows(lambda: recon.step(next(pick)), device, windows, per)
    peak = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None
    render_s = timed_windows(lambda: render_only(recon, next(pick)), device, windows, per)
    parts = breakdown(recon, device, [next(pick) for _ in range(min(20, per))])
    it_s = 1.0 / statistics.median(step_s)
    return {"num_surfels": recon.model.num_surfels, "num_views": v.num_views,
            "culled_surfels_per_view_median": int(np.median(culled)), "static_cull": recon.cull_capacity is not None,
            "near": cfg.near, "far": cfg.far, "cull_ahead": cfg.cull_ahead, "steps_measured": windows * per,
            "it_per_s": it_s, "step_ms_median": 1e3 * statistics.median(step_s),
            "step_ms_windows": [1e3 * x for x in step_s], "render_fwd_bwd_ms_median": 1e3 * statistics.median(render_s),
            "breakdown_ms": parts, "ratio_step_to_render_only": statistics.median(step_s) / statistics.median(render_s),
            "ratio_to_reference_36_it_s": it_s / REFERENCE_IT_S, "peak_memory_mib": peak,
            "epoch_estimate_s": v.num_views / it_s, "lidar": recon.use_lidar}


def report(name: str, r: dict, v_w: int, v_h: int) -> None:
    print(f"\n[{name}] {r['num_surfels']:,} surfels, {r['num_views']} views {v_w}x{v_h}, "
          f"~{r['culled_surfels_per_view_median']:,} culled surfels/view, near/far {r['near']}/{r['far']} m, box ahead {r['cull_ahead']} m, "
          f"{'static' if r['static_cull'] else 'exact'} culling")
    print(f"  step {r['step_ms_median']:.2f} ms = {r['it_per_s']:.1f} it/s | render-only fwd+bwd "
          f"{r['render_fwd_bwd_ms_median']:.2f} ms (step/render {r['ratio_step_to_render_only']:.2f}x) | "
          f"vs reference 36 it/s: {r['ratio_to_reference_36_it_s']:.2f}x (target >= 4x)")
    print("  breakdown (ms, synchronised): " + ", ".join(f"{k} {x:.2f}" for k, x in r["breakdown_ms"].items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--small", action="store_true", help="small synthetic scene (CPU)")
    ap.add_argument("--world", help="simulated world folder instead of the synthetic scene")
    ap.add_argument("--preset", help="recon preset YAML for --world (e.g. conf/recon/cpu.yaml)")
    ap.add_argument("--trip", help="group name (a trip token) of --world; default: the first")
    ap.add_argument("--data-root", default="data", help="where --world's segmentation cache lives")
    ap.add_argument("--set", action="append", default=[], help="ReconConfig override key=value (repeatable)")
    ap.add_argument("--baseline", action="append", default=None, metavar="KEY=VALUE",
                    help="also measure, in the same process on the same views, the config with these overrides "
                         "(repeatable; e.g. --baseline near=0.1 --baseline far=60.0 for the first GPU run's planes)")
    ap.add_argument("--baseline-exact-cull", action="store_true", help="the baseline culls with a host sync per step")
    ap.add_argument("--steps", type=int, default=None, help="measured steps (default 200 CUDA / 30 CPU)")
    ap.add_argument("--warmup", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (warp's CPU backend is serial)")
    ap.add_argument("--out", help="write the results as JSON")
    args = ap.parse_args()
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.threads)
    cuda = device.type == "cuda"
    steps = args.steps or (200 if cuda else 30)
    warmup = args.warmup if args.warmup is not None else (20 if cuda else 3)
    build, scene = world_recon(args, device) if args.world else synthetic_recon(args, device)
    recon = build({}, None)
    v = recon.views
    dev_name = torch.cuda.get_device_name(device) if cuda else f"cpu ({platform.processor() or platform.machine()})"
    res = {"device": dev_name, **scene, "main": measure(recon, device, steps, warmup)}
    if args.baseline is not None or args.baseline_exact_cull:
        del recon  # one model at a time on the device
        base = build(parse_overrides(args.baseline or []), False if args.baseline_exact_cull else None)
        res["baseline"] = {"overrides": args.baseline or [], **measure(base, device, steps, warmup)}
        res["speedup_vs_baseline"] = res["main"]["it_per_s"] / res["baseline"]["it_per_s"]
    print(json.dumps(res, indent=1))
    print(f"\n{res['scene']} on {dev_name}")
    report("main", res["main"], v.width, v.height)
    if "baseline" in res:
        report(f"baseline {' '.join(res['baseline']['overrides'])}", res["baseline"], v.width, v.height)
        print(f"  main / baseline: {res['speedup_vs_baseline']:.2f}x")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
