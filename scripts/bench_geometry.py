"""Benchmark of the per-training-sample geometry: mask splitting, resampling, permutations, and the evaluator.

    PYTHONPATH=. python scripts/bench_geometry.py [--device cpu|cuda] [--repeats 50] [--threads 1] [--out geometry.json]

Inputs are realistic for the training step: 50 predictions x 20 points (10 of them
polygons) over the 256 x 128 split mask (mapping.conventions.MASK_SPLIT_SHAPE) with
about 60 % coverage in blobs. Prints medians per sample and ratios to the per-element
numpy reference (split_element_by_mask), measured in the same process.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from scipy import ndimage

from benchmarks.harness import device_name, median_time, write_json
from mapping.conventions import MASK_SPLIT_SHAPE, NUM_POINTS, pseudo_label_grid
from mapping.data.records import MapElement, VectorMap
from mapping.eval.chamfer_ap import ScoredElement, evaluate_chamfer_ap
from mapping.geometry import (
    BevMask,
    grid_for_mask,
    permutations_torch,
    resample_polylines_torch,
    split_by_mask,
    split_element_by_mask,
)


def make_inputs(rng: np.random.Generator, num_queries: int = 50, num_polygons: int = 10):
    grid = grid_for_mask(MASK_SPLIT_SHAPE)
    noise = ndimage.gaussian_filter(rng.normal(size=grid.shape), 8)
    mask = noise > np.quantile(noise, 0.4)
    start = rng.uniform([-28, -13], [28, 13], size=(num_queries, 1, 2))
    pts = start + rng.normal(size=(num_queries, NUM_POINTS, 2)).cumsum(1) * 0.8
    ang = np.linspace(0, 2 * np.pi, NUM_POINTS)
    pts[:num_polygons] = start[:num_polygons] + 2.5 * np.stack([np.cos(ang), np.sin(ang)], -1)
    pts[:num_polygons, -1] = pts[:num_polygons, 0]
    closed = np.zeros(num_queries, dtype=bool)
    closed[:num_polygons] = True
    return grid, mask, pts, closed


def make_map(rng: np.random.Generator, num: int) -> VectorMap:
    """Map-like elements: gently curved dividers / boundaries, rectangular crossings."""
    els = []
    for _ in range(num):
        cls = int(rng.choice([0, 1, 2], p=[0.45, 0.15, 0.4]))
        x0, y0 = rng.uniform([-28, -14], [20, 14])
        if cls == 1:
            w, h = rng.uniform([3, 2], [8, 5])
            els.append(MapElement(cls, np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + h], [x0, y0 + h], [x0, y0]])))
        else:
            t = np.linspace(0.0, 1.0, int(rng.integers(2, 20)))
            length, bend = rng.uniform(5, 40), rng.uniform(-3, 3)
            els.append(MapElement(cls, np.stack([x0 + length * t, y0 + bend * t**2], axis=1)))
    return VectorMap(tuple(els))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5, help="untimed calls before each timing")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (data-loader workers use 1)")
    ap.add_argument("--eval-samples", type=int, default=20, help="samples of the evaluator's timing")
    ap.add_argument("--out", help="write the results (ms per sample) as JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    warm = args.warmup
    rng = np.random.default_rng(0)
    grid, mask, pts, closed = make_inputs(rng)
    res: dict = {"device": device_name(dev), "ms_per_sample": {}}
    ms = res["ms_per_sample"]

    ref = median_time(
        lambda: [split_element_by_mask(p, bool(c), mask, grid) for p, c in zip(pts, closed)],
        None, warm, max(5, args.repeats // 5),
    )
    ms["split_reference"] = ref * 1e3
    print(f"device {dev}, torch threads {args.threads}, {len(pts)} elements x {NUM_POINTS} points, mask {mask.shape}")
    print(f"split, numpy reference (per element loop): {ref * 1e3:8.3f} ms/sample  (baseline)")
    for dtype in (torch.float32, torch.float64):
        p_t = torch.tensor(pts, dtype=dtype, device=dev)
        c_t, m_t = torch.tensor(closed, device=dev), torch.tensor(mask, device=dev)
        t = median_time(lambda: split_by_mask(p_t, c_t, m_t, grid), dev, warm, args.repeats)
        res_ = split_by_mask(p_t, c_t, m_t, grid)
        ms[f"split_by_mask_{str(dtype)[6:]}"] = t * 1e3
        print(
            f"split_by_mask {str(dtype):14s}:            {t * 1e3:8.3f} ms/sample  "
            f"x{ref / t:6.1f} vs reference  ({len(res_.source)} runs)"
        )
    p32 = torch.tensor(pts, dtype=torch.float32, device=dev)
    t = median_time(lambda: resample_polylines_torch(p32, NUM_POINTS), dev, warm, args.repeats)
    ms["resample_polylines_torch"] = t * 1e3
    print(f"resample_polylines_torch (50 x 20 -> 20):     {t * 1e3:8.3f} ms/sample")
    t = median_time(lambda: permutations_torch(p32, torch.tensor(closed, device=dev)), dev, warm, args.repeats)
    ms["permutations_torch"] = t * 1e3
    print(f"permutations_torch (50 x 38 x 20):            {t * 1e3:8.3f} ms/sample")

    # evaluator: 20 samples of 30 smooth GT elements, each predicted with noise, plus 20 false positives
    gts, preds = {}, {}
    for s in range(args.eval_samples):
        gts[f"s{s}"] = make_map(rng, 30)
        noisy = [ScoredElement(e.cls, e.points + rng.normal(0, 0.4, 2), rng.uniform()) for e in gts[f"s{s}"].elements]
        false_pos = [ScoredElement(e.cls, e.points, rng.uniform()) for e in make_map(rng, 20).elements]
        preds[f"s{s}"] = noisy + false_pos
    t = median_time(lambda: evaluate_chamfer_ap(preds, gts), None, warm, 3)
    ms["evaluate_chamfer_ap_full"] = t / len(gts) * 1e3
    print(f"evaluate_chamfer_ap full range:               {t / len(gts) * 1e3:8.3f} ms/sample (CPU)")
    label_grid = pseudo_label_grid()  # observed mode with 1200 x 600 label masks
    masks = {}
    for token in gts:
        noise = ndimage.zoom(rng.normal(size=(60, 30)), 20, order=1)
        masks[token] = BevMask(noise > np.quantile(noise, 0.4), label_grid)
    t = median_time(lambda: evaluate_chamfer_ap(preds, gts, masks=masks), None, warm, 3)
    ms["evaluate_chamfer_ap_observed"] = t / len(gts) * 1e3
    print(f"evaluate_chamfer_ap observed area:            {t / len(gts) * 1e3:8.3f} ms/sample (CPU)")
    write_json(args.out, res)
    return res


if __name__ == "__main__":
    main()
