"""Where the time of one surfel render goes: host (Python, launches) vs device (kernels).

For each benchmark case (scripts/bench_surfel.py scenes) and each of forward and
forward + backward: the wall time of the calls returning (no sync: the host cost) and with
a sync (the total), medians; then a torch.profiler table of one case's forward + backward
(device time per kernel, host time per op) and a cProfile of its Python hotspots.

Usage: PYTHONPATH=. python scripts/profile_surfel.py --out DIR [--cases persp_c3,bev_c6] [--device cpu --small]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import statistics
import time

import torch

from benchmarks.harness import sync
from benchmarks.surfel_scenes import FULL, SMALL, _cotangents, bev_scene, fwd_bwd, perspective_scene
from engine.kernels.surfel_raster import render_surfels


def host_and_total(fn, dev: str, reps: int = 30, warmup: int = 5) -> tuple[float, float]:
    """Median ms until fn returns (host) and until the device is idle (total)."""
    for _ in range(warmup):
        fn()
    sync(dev)
    host, total = [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        host.append(time.perf_counter() - t0)
        sync(dev)
        total.append(time.perf_counter() - t0)
    return statistics.median(host) * 1e3, statistics.median(total) * 1e3


def profile_case(name, params, cams, dev: str, out_dir: str) -> str:
    cot = _cotangents(render_surfels(*params, cams))
    step = lambda: fwd_bwd(render_surfels, params, cams, cot)  # noqa: E731
    for _ in range(5):
        step()
    sync(dev)
    acts = [torch.profiler.ProfilerActivity.CPU]
    if dev.startswith("cuda"):
        acts.append(torch.profiler.ProfilerActivity.CUDA)
    with torch.profiler.profile(activities=acts) as prof:
        for _ in range(10):
            step()
        sync(dev)
    ka = prof.key_averages()
    by_device = ka.table(sort_by="self_cuda_time_total" if len(acts) > 1 else "self_cpu_time_total", row_limit=25)
    pr = cProfile.Profile()
    pr.enable()
    for _ in range(50):
        step()
    sync(dev)
    pr.disable()
    s = io.StringIO()
    pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(30)
    with open(os.path.join(out_dir, f"profile_{name}.txt"), "w") as f:
        f.write(f"{name}: torch.profiler, 10 forward+backward steps\n{by_device}\n")
        f.write(ka.table(sort_by="self_cpu_time_total", row_limit=25))
        f.write("\ncProfile, 50 forward+backward steps (profiling slows Python about 2x)\n" + s.getvalue())
    return by_device


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--cases", default="persp_c3,bev_c6", help="cases profiled in detail")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cuda")
    ap.add_argument("--small", action="store_true")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    dev = "cuda:0" if args.device == "cuda" else "cpu"
    cfg = SMALL if args.small else FULL
    cases = {"persp_c3": perspective_scene(cfg, 3, dev), "persp_c6": perspective_scene(cfg, 6, dev),
             "bev_c6": bev_scene(cfg, 6, dev)}
    rows = {}
    for name, (params, cams) in cases.items():
        cot = _cotangents(render_surfels(*params, cams))

        def fwd():
            with torch.no_grad():
                render_surfels(*params, cams)

        rows[name] = {"fwd_host_total_ms": host_and_total(fwd, dev),
                      "fwd_bwd_host_total_ms": host_and_total(lambda: fwd_bwd(render_surfels, params, cams, cot), dev)}
        print(name, json.dumps(rows[name]))
    with open(os.path.join(args.out, "host_total.json"), "w") as f:
        json.dump(rows, f, indent=2)
    for name in args.cases.split(","):
        table = profile_case(name, *cases[name], dev, args.out)
        print(table[:6000])


if __name__ == "__main__":
    main()
