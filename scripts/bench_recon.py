"""Benchmark of the surfel optimisation: it/s and views/s of each step engine, and of small groups in flight.

Step engines (engine.recon.config.StepEngine), measured in one process on the same scene,
one model on the device at a time:
- graph:  the fused step replayed as one CUDA graph per reconstruction (the default on CUDA)
- fused:  the fused step run eagerly (recon.engine.cuda_graph=false; the default on the CPU)
- former: the torch glue around the renderer of before (recon.engine.fused=false): the baseline
First a check: from one start, --check-steps steps of every engine on the same views; their
losses must agree within --check-rtol (float rounding: atomics, warp vs torch elementwise
functions); the script exits with status 1 after the table if they do not.

Scenes:
- synthetic (default): benchmarks.road's procedural road, images rendered from a truth field;
  needs only warp, torch, numpy, scipy and OpenCV (the GPU bundle). Reference scale: 307 m,
  5 cm surfels (~2 M), 800 x 225 px, six cameras every 0.7 m (~2600 views). `--small` shrinks
  it for a CPU (60 m, 10 cm, 200 x 56 px).
- a simulated world on disk: `--world data/worlds/default-<hash> --preset conf/recon/cpu.yaml`
  reconstructs its first group (or `--trip`), with segmentations from the cache under
  `--data-root` (needs the project's CPU dependencies: OmegaConf/Hydra).

Per engine (medians over windows of steps, device synchronised around each window, after
warm-up): it/s of the full step (= views/s: one view a step), a breakdown on separate
synchronised calls for the eager engines (cull, forward = cull + render + losses, backward,
Adam), visible surfels, peak memory, the ratio to the former engine and to the reference's
36 it/s (A100, 1.8 M surfels; the issue's target on an H100 is >= 150 it/s).

Groups (`--groups K`, 0 = skip): K small scenes like a label pipeline's groups (a 256 x 64 rig,
one trip each) optimised one after another and then together (engine.recon.optimize.optimise_many,
each graph on its own stream): views/s of both, with the default engine.

`--baseline KEY=VALUE ...` (and/or `--baseline-exact-cull`) also measures the default engine with
these ReconConfig overrides in the same process.

`--trips N` (synthetic scene) splits the views and LiDAR returns into N trips (frame k goes to
trip k mod N) for the multi-trip pose correction (engine.recon.pose), which steps on the torch
engine whatever the engine is: `--trips 3 --set pose_correction=true --engines former --baseline
pose_correction=false` gives its cost per step against the default engine without it, and the
construction time (construct_s: the trips' registration) of both.

Usage: PYTHONPATH=. python scripts/bench_recon.py --device cuda --out bench_recon_cuda.json
       PYTHONPATH=. python scripts/bench_recon.py --device cpu --small
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics

import numpy as np
import torch

from benchmarks.harness import Phases, Stopwatch, device_name, timed_windows, write_json
from benchmarks.road import synthetic_road
from engine.kernels.surfel_raster import render_surfels
from engine.recon.config import ReconConfig, StepEngine
from engine.recon.optimize import Reconstruction, make_reconstruction, optimise_many
from engine.recon.pose import TripLayout
from engine.recon.views import cull_view

REFERENCE_IT_S = 36.0  # reference implementation, A100, 1.8 M surfels (REFERENCE.md)
TARGET_IT_S = 150.0  # issue 21: reference scale on an H100
FULL = dict(length=307.0, spacing=0.05, width=800, height=225, frame_step=0.7)
SMALL = dict(length=60.0, spacing=0.1, width=200, height=56, frame_step=0.7)
GROUP = dict(length=25.0, spacing=0.1, width=256, height=64, frame_step=1.2)  # ~ a default-world trip
ENGINES = {"graph": StepEngine(), "fused": StepEngine(cuda_graph=False), "former": StepEngine(fused=False)}


def parse_overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        if not key or not value:
            raise SystemExit(f"--set / --baseline expect key=value, got {item!r}")
        out[key] = json.loads(value) if value[0] in "[{0123456789-tfn" else value
    return out


def synthetic_recon(args, device):
    """(build(overrides, static_cull) -> Reconstruction over one shared scene, scene info)."""
    scale = SMALL if args.small else FULL
    cfg = dataclasses.replace(ReconConfig(spacing=scale["spacing"]), **parse_overrides(args.set))
    with Stopwatch() as scene:
        road = synthetic_road(scale["length"], cfg.spacing, cfg.radius, scale["width"], scale["height"], scale["frame_step"],
                              device, seed=0, cull=(cfg.cull_ahead, cfg.cull_behind, cfg.cull_width))
    trips = split_trips(road, args.trips) if args.trips > 1 else None

    def build(overrides: dict, static_cull=None):
        c = dataclasses.replace(cfg, **overrides)
        return make_reconstruction(road.poses, road.views, c, road.lidar_points, grid=road.grid,
                                   static_cull=static_cull, trips=trips)

    return build, {"scene": "synthetic-small" if args.small else "synthetic-reference", **scale,
                   "build_s": scene.seconds}


def split_trips(road, n: int) -> TripLayout:
    """Frame k of the synthetic road (all its cameras) as trip k mod n; LiDAR return q as trip q mod n."""
    cams = road.views.num_views // len(road.poses)
    view_trip = (np.arange(road.views.num_views) // cams) % n
    centres = road.views.cam_centres[:, :2]
    pivots = np.stack([centres[view_trip == k].mean(0) for k in range(n)])
    return TripLayout(view_trip, pivots, np.arange(len(road.lidar_points)) % n)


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

    def build(overrides: dict, static_cull=None):
        return make_reconstruction(poses, views, dataclasses.replace(cfg, **overrides), lidar, static_cull=static_cull)

    return build, {"scene": f"{store.root.name}/{group.name}", "preset": args.preset,
                   "width": views.width, "height": views.height}


def breakdown(recon: Reconstruction, device, order: list[int]) -> dict:
    """Median ms of cull, forward (cull + render + losses), backward and Adam (eager engines)."""
    c, phase = recon.cfg, Phases(device, ("cull", "forward", "backward", "adam"))
    for i in order:
        with phase("cull"):
            if recon.cfg.engine.fused:
                recon.step_inputs(i)
            else:
                cull_view(recon.model.xy, recon.views, i, c.cull_ahead, c.cull_behind, c.cull_width)
        with phase("forward"):
            total, _ = recon.view_losses(i)
        with phase("backward"):
            total.backward()
        with phase("adam"):
            recon.optimizer.step()
            recon.optimizer.zero_grad(set_to_none=True)
    return {k: 1e3 * v for k, v in phase.medians().items()}


def render_only(recon: Reconstruction, i: int) -> None:
    c, m = recon.cfg, recon.model
    idx = cull_view(m.xy, recon.views, i, c.cull_ahead, c.cull_behind, c.cull_width)
    inputs = [t.detach().requires_grad_(True) for t in m.render_inputs(idx)]
    out = render_surfels(*inputs, recon.views.camera(i, c.near, c.far))
    (out.features.sum() + out.depth.sum() + out.alpha.sum()).backward()


def measure(recon: Reconstruction, device, steps: int, warmup: int, eager: bool) -> dict:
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
    g = recon.graph
    res = {"num_surfels": recon.model.num_surfels, "num_views": v.num_views,
           "culled_surfels_per_view_median": int(np.median(culled)), "cull_table": recon.cull is not None,
           "steps_measured": windows * per, "step_ms_median": 1e3 * statistics.median(step_s),
           "step_ms_windows": [1e3 * x for x in step_s], "it_per_s": 1.0 / statistics.median(step_s),
           "peak_memory_mib": peak, "epoch_estimate_s": v.num_views * statistics.median(step_s),
           "lidar": recon.use_lidar, "graph": None if g is None else
           {"captures": g.captures, "replays": g.replays, "error": g.error}}
    res["views_per_s"] = res["it_per_s"]  # one view per step
    res["ratio_to_reference_36_it_s"] = res["it_per_s"] / REFERENCE_IT_S
    if eager:
        render_s = timed_windows(lambda: render_only(recon, next(pick)), device, windows, per)
        res["render_fwd_bwd_ms_median"] = 1e3 * statistics.median(render_s)
        res["breakdown_ms"] = breakdown(recon, device, [next(pick) for _ in range(min(20, per))])
    return res


def check_fused_kernels(device) -> dict:
    """engine.recon.fused's ops against their torch twins on random inputs (values and gradients; the
    tests' checks, for a device where pytest may be missing)."""
    from engine.recon import fused

    rng = np.random.default_rng(0)
    out, ok = {}, True
    for dtype in (torch.float32, torch.float64):
        t = lambda a: torch.tensor(np.asarray(a, dtype=np.float64), dtype=dtype, device=device)  # noqa: E731
        n, k = 300, 6
        params = [t(rng.normal(0, 0.1, n)), t(rng.standard_normal((n, 4))), t(rng.normal(-2.5, 0.3, (n, 2))),
                  t(rng.normal(2, 1, n)), t(rng.standard_normal((n, 3))), t(rng.standard_normal((n, k)))]
        xy = t(rng.uniform(-3, 3, (n, 2)))
        nb = torch.tensor(rng.integers(-1, n, (n, 4)), dtype=torch.int64, device=device)
        idx = torch.tensor(np.r_[rng.permutation(n)[:200], rng.integers(0, n, 56)], dtype=torch.int32, device=device)
        count = torch.tensor([200], dtype=torch.int32, device=device)
        lz, lh = t(rng.normal(0, 0.1, n)), t(rng.uniform(size=n) < 0.6)
        h, w = 37, 53
        pix = [t(rng.uniform(0, 1, (h, w, 3 + k))), t(rng.uniform(0.3, 1, (h, w))), t(rng.normal(0, 0.2, 3)),
               t(rng.normal(0, 0.05, 3))]
        mask = t(rng.uniform(size=(h, w)) < 0.7)
        image = torch.tensor(rng.integers(0, 256, (h, w, 3)), dtype=torch.uint8, device=device)
        seg = torch.tensor(rng.integers(0, k, (h, w)), dtype=torch.uint8, device=device)
        cases = {"step_inputs": (fused.step_inputs, fused._step_inputs, params,
                                 lambda f, p: f(*p, xy, idx, count, nb, lz, lh)),
                 "pixel_losses": (fused.pixel_losses, fused._pixel_losses, pix,
                                  lambda f, p: (f(*p, mask, image, seg, True),))}
        for name, (op, twin, inputs, call) in cases.items():
            res = []
            for f in (op, twin):
                ps = [x.clone().requires_grad_(True) for x in inputs]
                outs = call(f, ps)
                g = np.random.default_rng(1)
                sum((o * torch.tensor(g.standard_normal(o.shape), dtype=dtype, device=device)).sum()
                    for o in outs).backward()
                res.append([o.detach() for o in outs] + [torch.zeros_like(p) if p.grad is None else p.grad for p in ps])
            rel = max(float((a - b).double().norm() / b.double().norm().clamp_min(1e-30)) for a, b in zip(*res))
            tol = 1e-5 if dtype == torch.float32 else 1e-11  # rounding: warp vs torch, atomics in any order
            out[f"{name}_{str(dtype)[-7:]}"] = rel
            ok &= rel < tol and all(bool(torch.isfinite(a).all()) for a in res[0])
    out["passed"] = ok
    return out


def check_engines(build, engines: list[str], steps: int, rtol: float) -> dict:
    """The same steps from the same start with every engine: losses per step against the former engine's
    (max over loss terms of the largest difference over the steps / the term's largest value)."""
    runs = {}
    for name in engines:
        r = build({"engine": ENGINES[name]})
        order = r.order(0)
        runs[name] = torch.stack([r.step(order[k % len(order)]).detach().cpu() for k in range(steps)])
        del r
    ref = runs.get("former", next(iter(runs.values())))
    out = {"steps": steps, "rtol": rtol, "passed": True, "max_rel_diff": {}}
    for name, losses in runs.items():
        # per loss term, relative to the term's largest value over the steps (a term near 0, like the
        # smoothness of a flat start, has rounding-level differences that are large relative to itself)
        rel = float(((losses - ref).abs().amax(0) / ref.abs().amax(0).clamp_min(1e-12)).max())
        out["max_rel_diff"][name] = rel
        out["passed"] &= bool(torch.isfinite(losses).all()) and rel <= rtol
    return out


def bench_groups(device, k: int, steps: int, warmup: int) -> dict:
    """K small scenes (label-pipeline groups): views/s one group after another vs all K in flight."""
    roads = [synthetic_road(GROUP["length"], GROUP["spacing"], 7.0, GROUP["width"], GROUP["height"],
                            GROUP["frame_step"], device, seed=s, cull=(25.0, 1.0, 40.0)) for s in range(k)]
    cfg = ReconConfig(spacing=GROUP["spacing"], cull_ahead=25.0, epochs=1)

    def recons():
        return [make_reconstruction(r.poses, r.views, cfg, r.lidar_points, grid=r.grid) for r in roads]

    def run(rs, together: bool) -> float:
        for r in rs:  # warm-up (and the graph capture) outside the clock
            for _ in range(warmup):
                r.step(r.order(0)[r.step_index % r.views.num_views])
        for r in rs:
            r.total_steps = r.step_index + steps
        with Stopwatch(device) as sw:
            if together:
                optimise_many(rs, progress=False)
            else:
                for r in rs:
                    optimise_many([r], progress=False)
        return k * steps / sw.seconds

    one = run(recons(), False)
    many = run(recons(), True)
    return {"groups": k, "steps_per_group": steps, "views": roads[0].views.num_views,
            "image": f"{GROUP['width']}x{GROUP['height']}", "surfels": roads[0].grid.num_surfels,
            "views_per_s_one_at_a_time": one, "views_per_s_together": many, "speedup": many / one}


def report(name: str, r: dict, base: dict | None) -> str:
    ratio = f", {r['it_per_s'] / base['it_per_s']:.2f}x former" if base is not None else ""
    line = (f"  {name:8s} step {r['step_ms_median']:7.2f} ms = {r['it_per_s']:7.1f} it/s (views/s){ratio}, "
            f"{r['ratio_to_reference_36_it_s']:.2f}x the reference's 36 it/s")
    if "breakdown_ms" in r:
        line += " | " + ", ".join(f"{k} {x:.2f}" for k, x in r["breakdown_ms"].items()) + " ms"
        line += f" | render-only f+b {r['render_fwd_bwd_ms_median']:.2f} ms"
    if r.get("graph") and r["graph"]["error"]:
        line += f" | graph FAILED: {r['graph']['error']}"
    if "construct_s" in r:
        line += f" | construction {r['construct_s']:.1f} s" + ("" if r.get("fused", True) else ", torch engine")
    return line


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--small", action="store_true", help="small synthetic scene (CPU)")
    ap.add_argument("--world", help="simulated world folder instead of the synthetic scene")
    ap.add_argument("--preset", help="recon preset YAML for --world (e.g. conf/recon/cpu.yaml)")
    ap.add_argument("--trip", help="group name (a trip token) of --world; default: the first")
    ap.add_argument("--data-root", default="data", help="where --world's segmentation cache lives")
    ap.add_argument("--set", action="append", default=[], help="ReconConfig override key=value (repeatable)")
    ap.add_argument("--trips", type=int, default=1, help="synthetic scene: split into this many trips "
                    "(for pose_correction)")
    ap.add_argument("--engines", nargs="+", choices=list(ENGINES), default=None,
                    help="default: graph fused former on CUDA, fused former on the CPU")
    ap.add_argument("--baseline", action="append", default=None, metavar="KEY=VALUE",
                    help="also measure the default engine with these ReconConfig overrides (repeatable)")
    ap.add_argument("--baseline-exact-cull", action="store_true", help="that config culls with a host sync per step")
    ap.add_argument("--steps", type=int, default=None, help="measured steps per engine (default 200 CUDA / 30 CPU)")
    ap.add_argument("--warmup", type=int, default=None)
    ap.add_argument("--check-steps", type=int, default=None, help="steps of the engines' agreement check")
    ap.add_argument("--check-rtol", type=float, default=1e-2,
                    help="losses may differ this much (relative): Adam turns rounding differences of tiny "
                         "gradients into parameter moves of ~lr")
    ap.add_argument("--groups", type=int, default=None, help="small groups in flight (default 8 CUDA / 0 CPU)")
    ap.add_argument("--group-steps", type=int, default=None, help="measured steps per group (default 100 / 10)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (warp's CPU backend is serial)")
    ap.add_argument("--out", help="write the results as JSON")
    args = ap.parse_args()
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.threads)
    cuda = device.type == "cuda"
    engines = args.engines or (["graph", "fused", "former"] if cuda else ["fused", "former"])
    steps = args.steps or (200 if cuda else 30)
    warmup = args.warmup if args.warmup is not None else (20 if cuda else 3)
    build, scene = world_recon(args, device) if args.world else synthetic_recon(args, device)
    res = {"device": device_name(device), "torch": torch.__version__, **scene, "engines": {}}
    res["kernels"] = check_fused_kernels(device)
    print("fused kernels vs twins:", json.dumps(res["kernels"]))
    res["check"] = check_engines(build, engines, args.check_steps or (30 if cuda else 6), args.check_rtol)
    print("engines agree:", json.dumps(res["check"]))
    for name in engines:
        with Stopwatch(device) as sw:
            recon = build({"engine": ENGINES[name]})
        built = {"construct_s": sw.seconds, "fused": recon.fused}  # with pose_correction: registration
        res["engines"][name] = {**built, **measure(recon, device, steps, warmup, eager=name != "graph" or not cuda)}
        del recon  # one model at a time on the device
    if args.baseline is not None or args.baseline_exact_cull:
        with Stopwatch(device) as sw:
            base = build(parse_overrides(args.baseline or []), False if args.baseline_exact_cull else None)
        built = {"construct_s": sw.seconds, "fused": base.fused}
        res["baseline_config"] = {"overrides": args.baseline or [], **built, **measure(base, device, steps, warmup, True)}
        del base
    k = args.groups if args.groups is not None else (8 if cuda else 0)
    if k:
        res["groups"] = bench_groups(device, k, args.group_steps or (100 if cuda else 10), warmup=5)
    former = res["engines"].get("former")
    if former is not None:
        res["speedup_vs_former"] = {n: r["it_per_s"] / former["it_per_s"] for n, r in res["engines"].items()}
    write_json(args.out, res)
    print(json.dumps(res, indent=1))
    first = next(iter(res["engines"].values()))
    print(f"\n{res['scene']} on {res['device']}: {first['num_surfels']:,} surfels, {first['num_views']} views "
          f"{scene['width']}x{scene['height']}, ~{first['culled_surfels_per_view_median']:,} culled surfels/view")
    for name, r in res["engines"].items():
        print(report(name, r, former))
    if "baseline_config" in res:
        print(report("config", res["baseline_config"], former) + f"  ({' '.join(res['baseline_config']['overrides'])})")
    if "groups" in res:
        g = res["groups"]
        print(f"  groups   {g['groups']} x {g['image']} ({g['surfels']:,} surfels, {g['views']} views): "
              f"{g['views_per_s_one_at_a_time']:.0f} views/s one at a time, {g['views_per_s_together']:.0f} together "
              f"({g['speedup']:.2f}x)")
    best = max(r["it_per_s"] for r in res["engines"].values())
    print(f"  target >= {TARGET_IT_S:.0f} it/s at reference scale on an H100: best {best:.1f} it/s"
          + ("" if not args.small and not args.world else " (not the reference scene)"))
    print(f"  fused kernels vs twins: {'PASS' if res['kernels']['passed'] else 'FAIL'}; "
          f"engines agree within {args.check_rtol}: {'PASS' if res['check']['passed'] else 'FAIL'}")
    return 0 if res["check"]["passed"] and res["kernels"]["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
