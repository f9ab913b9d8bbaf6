"""Benchmark of the soft rasteriser: warp kernels vs the pure-torch twin, same process.

Cases (M elements of L = 20 points, half polygons, in (row, col) pixels):
- cpu:  small (M = 16 on 64 x 32), since warp's CPU backend runs one thread;
- cuda: the training loss (M = 200: 4 samples x 50 queries, 256 x 128) and the matching
  cost (M = 136: 2 x (50 + 10 subsegments) + 16 labels, 128 x 64), float32.
Each reports the median of --iters timed runs after warm-up (CUDA synchronised) of the
forward alone and of forward + backward, and the ratio twin / warp.

Usage: PYTHONPATH=. python scripts/bench_soft_raster.py [--device cpu|cuda|all] [--iters 20] [--warmup 3] [--out soft_raster.json]
The CUDA numbers are meant to be produced on the GPU machine:
    PYTHONPATH=. python scripts/bench_soft_raster.py --device cuda
"""

from __future__ import annotations

import argparse

import torch

from benchmarks.harness import device_name, median_time, write_json
from engine.kernels.soft_raster import _soft_raster, soft_raster

CASES = {
    "cpu": [("small", 16, (64, 32))],
    "cuda": [("loss", 200, (256, 128)), ("cost", 136, (128, 64))],
}


def _inputs(m: int, shape: tuple[int, int], device: str, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    h, w = shape
    start = torch.rand(m, 1, 2, generator=g) * torch.tensor([h, w])
    steps = torch.randn(m, 19, 2, generator=g).cumsum(1) * (h / 20)  # wandering elements
    pts = torch.cat([start, start + steps], 1)
    is_polygon = torch.arange(m) % 2 == 1
    return pts.to(device), is_polygon.to(device)


def run(device: str, iters: int, warmup: int = 3) -> list[dict]:
    """The table's rows for one device (printed as they come)."""
    kind = "cuda" if device.startswith("cuda") else "cpu"
    name = device_name(device) + (" (warp: one thread)" if kind == "cpu" else "")
    print(f"device {device}: {name}")
    rows = []
    print(f"{'case':<8}{'M':>5}{'H x W':>11}  {'pass':<10}{'warp ms':>10}{'torch ms':>10}{'torch/warp':>12}")
    for case, m, shape in CASES[kind]:
        pts, is_polygon = _inputs(m, shape, device)
        leaf = pts.clone().requires_grad_(True)
        cot = torch.rand(m, *shape, device=device)

        def fwd(f):
            with torch.no_grad():
                f(pts, is_polygon, shape)

        def fwd_bwd(f):
            out = f(leaf, is_polygon, shape)
            (g,) = torch.autograd.grad(out, leaf, cot)
            return g

        for label, fn in (("forward", fwd), ("fwd+bwd", fwd_bwd)):
            t_warp = 1e3 * median_time(lambda: fn(soft_raster), device, warmup, iters)
            t_torch = 1e3 * median_time(lambda: fn(_soft_raster), device, warmup, iters)
            size = f"{shape[0]}x{shape[1]}"
            print(f"{case:<8}{m:>5}{size:>11}  {label:<10}{t_warp:>10.3f}{t_torch:>10.3f}{t_torch / t_warp:>12.1f}")
            rows.append({"device": name, "case": case, "M": m, "shape": list(shape), "pass": label,
                         "warp_ms": t_warp, "torch_ms": t_torch, "torch_over_warp": t_torch / t_warp})
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="all", help="cpu, cuda, cuda:N or all")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--out", help="write the rows as JSON here")
    args = ap.parse_args(argv)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else []) if args.device == "all" else [args.device]
    rows = [r for d in devices for r in run(d, args.iters, args.warmup)]
    write_json(args.out, {"rows": rows})
    return rows


if __name__ == "__main__":
    main()
