"""Benchmark of the soft rasteriser: warp kernels vs the pure-torch twin, same process.

Cases (M elements of L = 20 points, half polygons, in (row, col) pixels):
- cpu:  small (M = 16 on 64 x 32), since warp's CPU backend runs one thread;
- cuda: the training loss (M = 200: 4 samples x 50 queries, 256 x 128) and the matching
  cost (M = 136: 2 x (50 + 10 subsegments) + 16 labels, 128 x 64), float32.
Each reports the median of --iters timed runs after warm-up (CUDA synchronised) of the
forward alone and of forward + backward, and the ratio twin / warp.

Usage: python scripts/bench_soft_raster.py [--device cpu|cuda|all] [--iters 20]
The CUDA numbers are meant to be produced on the GPU machine:
    python scripts/bench_soft_raster.py --device cuda
"""

from __future__ import annotations

import argparse
import time

import torch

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


def _median_ms(fn, device: str, iters: int) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(iters):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return times[len(times) // 2]


def run(device: str, iters: int) -> None:
    kind = "cuda" if device.startswith("cuda") else "cpu"
    name = torch.cuda.get_device_name(device) if kind == "cuda" else "CPU (warp: one thread)"
    print(f"device {device}: {name}")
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
            t_warp = _median_ms(lambda: fn(soft_raster), device, iters)
            t_torch = _median_ms(lambda: fn(_soft_raster), device, iters)
            size = f"{shape[0]}x{shape[1]}"
            print(f"{case:<8}{m:>5}{size:>11}  {label:<10}{t_warp:>10.3f}{t_torch:>10.3f}{t_torch / t_warp:>12.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="all", help="cpu, cuda, cuda:N or all")
    ap.add_argument("--iters", type=int, default=20)
    args = ap.parse_args()
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else []) if args.device == "all" else [args.device]
    for d in devices:
        run(d, args.iters)


if __name__ == "__main__":
    main()
