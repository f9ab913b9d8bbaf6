"""Benchmark of the mask-aware assignment per sample and decoder layer.

Problems: 50 queries x 20 points; 5-25 pseudo-labels, some of them fragments of one
element interrupted by the mask; 0-8 predictions split into 2-3 subsegments (most of
them predictions of a fragmented element, the rest distractors), others with 0-1
subsegments. Costs come from mapping.train.costs.build_problem (timed separately).

Timed on the same problems (one AssignmentProblem = one sample and decoder layer):
- hungarian: plain one-to-one training (assign mask_aware=False);
- ours: the default config (bounded subsets, dual bound, pruned CP-SAT);
- cpsat_full: the same subsets, the whole program handed to CP-SAT (no relaxation bound);
- exhaustive: the paper's program over every same-class subset (our solver), the
  optimum the bounded candidates are compared with;
- reference: the published implementation's approach as written (subsets of all
  border-touching labels by itertools.combinations, no cap; a local Hungarian per
  (prediction, subset); the full binary program with x for every pair, y for every
  (splittable prediction, subset), the inf-cost ones fixed to 0 by constraints, and
  uncapped one-to-one matches of splittable predictions; no time limit). PuLP/CBC is not
  installed here, so that program goes to CP-SAT with one worker and no limits (CBC is
  single-threaded as the reference calls it).

Usage: python scripts/bench_assign.py [--problems 100] [--seed 0] [--threads 2]
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import platform
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from ortools.sat.python import cp_model
from scipy.optimize import linear_sum_assignment

from mapping.conventions import BEV, NUM_POINTS, normalize_points
from mapping.train.assign import AssignConfig, assign, assign_batch
from mapping.train.costs import AssignmentProblem, CostConfig, build_problem

Q = 50


def _resample(pts: np.ndarray, n: int = NUM_POINTS) -> np.ndarray:
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], 1)


def _piece(pts: np.ndarray, a: float, b: float) -> np.ndarray:
    """The part of a polyline between arc-length fractions a < b, resampled."""
    dense = _resample(pts, 200)
    a, b = np.clip([a, b], 0.0, 1.0)
    return _resample(dense[int(a * 199) : max(int(b * 199), int(a * 199) + 1) + 1])


def _polyline(rng) -> np.ndarray:
    x0, y0 = rng.uniform(-28, 28), rng.uniform(-14, 14)
    heading = rng.normal(0, 0.25) + (np.pi / 2 if rng.random() < 0.2 else 0.0) + (np.pi if rng.random() < 0.5 else 0)
    length = rng.uniform(15, 50)
    t = np.linspace(0, 1, 30)
    ang = heading + rng.normal(0, 0.15) * t
    xy = np.stack([x0 + np.cumsum(np.cos(ang)) * length / 30, y0 + np.cumsum(np.sin(ang)) * length / 30], 1)
    xy = np.clip(xy, [BEV.x_range[0], BEV.y_range[0]], [BEV.x_range[1], BEV.y_range[1]])
    return _resample(xy)


def _crossing(rng) -> np.ndarray:
    cx, cy, w, h = rng.uniform(-25, 25), rng.uniform(-10, 10), rng.uniform(1.5, 2.5), rng.uniform(3, 6)
    ring = np.array([[cx - w, cy - h], [cx - w, cy + h], [cx + w, cy + h], [cx + w, cy - h], [cx - w, cy - h]])
    return _resample(ring)  # closed: first == last


def make_problem(rng, cost_cfg: CostConfig):
    """(AssignmentProblem, touches_border (G,) bool) of one synthetic sample."""
    target_labels = int(rng.integers(5, 26))
    n_split = int(rng.integers(0, 9))
    labels, classes, touches, preds, logits, subs = [], [], [], [], [], []
    n_true_split = 0
    while len(labels) < target_labels:
        cls = int(rng.choice(3, p=[0.45, 0.15, 0.4]))
        full = _crossing(rng) if cls == 1 else _polyline(rng)
        pred = full + rng.normal(0, 0.5, 2) + rng.normal(0, 0.25, full.shape)
        logit = np.full(3, -3.0)
        logit[cls] = rng.normal(1.5, 1.0)
        k = int(rng.integers(2, 4)) if cls != 1 and n_true_split < max(0, n_split - 1) else 1
        if k > 1 and len(labels) + k <= target_labels + 1:
            n_true_split += 1
            cuts = np.sort(rng.uniform(0.15, 0.85, k - 1))
            bounds = [0.0] + [c for cut in cuts for c in (cut - 0.06, cut + 0.06)] + [1.0]
            pieces = [(bounds[2 * i], bounds[2 * i + 1]) for i in range(k)]
            for a, b in pieces:
                labels.append(_piece(full, a, b))
                classes.append(cls)
                touches.append(True)
            subs.append([_piece(pred, a + rng.normal(0, 0.02), b + rng.normal(0, 0.02)) for a, b in pieces])
        else:
            labels.append(full)
            classes.append(cls)
            touches.append(bool(rng.random() < 0.5))
            subs.append([pred] if rng.random() < 0.7 else [_piece(pred, 0.0, rng.uniform(0.4, 0.9))])
        preds.append(pred)
        logits.append(logit)
    while len(preds) < Q:  # background queries: random elements, low scores
        pred = _polyline(rng)
        preds.append(pred)
        logits.append(rng.normal(-2.5, 1.0, 3))
        u = rng.random()
        if u < 0.25:
            subs.append([])
        elif u < 0.8 or n_true_split >= n_split:
            subs.append([_piece(pred, 0.0, rng.uniform(0.3, 1.0))])
        else:
            n_true_split += 1
            subs.append([_piece(pred, 0.0, 0.4), _piece(pred, 0.55, 1.0)])
    order = rng.permutation(Q)  # queries in no particular order
    norm = lambda a: torch.tensor(normalize_points(np.asarray(a)), dtype=torch.float32)  # noqa: E731
    problem = build_problem(
        torch.tensor(np.array(logits)[order], dtype=torch.float32),
        norm(np.array(preds)[order]),
        torch.tensor(classes),
        norm(np.array(labels)),
        [norm(np.array(subs[i])) if len(subs[i]) else None for i in order],
        cost_cfg,
    )
    return problem, np.array(touches)


def reference_assign(problem: AssignmentProblem, touches: np.ndarray, scale: float = 1e4):
    """The published implementation's assignment (see the module docstring); returns (cost, #vars)."""
    q, g = problem.o2o_cost.shape
    counts = problem.subsegment_counts()
    starts = np.cumsum(counts) - counts
    split = np.flatnonzero(counts >= 2)
    touch = list(np.flatnonzero(touches))
    max_splits = int(counts.max()) if len(split) else 1
    subsets = []
    for size in range(2, min(max_splits, len(touch)) + 1):
        subsets += itertools.combinations(touch, size)
    subsets = [s for s in subsets if len({int(problem.label_classes[j]) for j in s}) == 1]
    if not subsets:
        r, c = linear_sum_assignment(problem.o2o_cost)
        return float(problem.o2o_cost[r, c].sum()), 0
    o2m = np.full((len(split), len(subsets)), np.inf)
    for p, i in enumerate(split):
        rows = starts[i] + np.arange(counts[i])
        for s, subset in enumerate(subsets):
            if len(subset) == counts[i]:
                local = problem.sub_cost[rows][:, list(subset)]
                lr, lc = linear_sum_assignment(local)
                o2m[p, s] = local[lr, lc].sum()
    model = cp_model.CpModel()
    x = {(i, j): model.new_bool_var("") for i in range(q) for j in range(g)}
    y = {(p, s): model.new_bool_var("") for p in range(len(split)) for s in range(len(subsets))}
    for j in range(g):
        model.add(
            sum(x[i, j] for i in range(q))
            + sum(y[p, s] for p in range(len(split)) for s, sub in enumerate(subsets) if j in sub)
            == 1
        )
    split_set = set(split.tolist())
    for i in range(q):
        if i not in split_set:
            model.add(sum(x[i, j] for j in range(g)) <= 1)
    for p in range(len(split)):
        model.add(sum(y[p, s] for s in range(len(subsets))) <= 1)
    for p, i in enumerate(split):
        for j in range(g):
            covering = [s for s, sub in enumerate(subsets) if j in sub]
            if covering:
                model.add(x[i, j] + sum(y[p, s] for s in covering) <= 1)
    terms = [int(round(problem.o2o_cost[i, j] * scale)) * x[i, j] for i in range(q) for j in range(g)]
    for (p, s), var in y.items():
        if np.isinf(o2m[p, s]):
            model.add(var == 0)
        else:
            terms.append(int(round(o2m[p, s] * scale)) * var)
    model.minimize(sum(terms))
    solver = cp_model.CpSolver()
    solver.parameters.num_workers = 1
    code = solver.solve(model)
    assert code == cp_model.OPTIMAL, solver.status_name(code)
    return solver.objective_value / scale, len(x) + len(y)


def _timed(fn, *args, repeats: int = 1):
    """(result, median wall ms over repeats): the median damps other processes' noise."""
    ms = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn(*args)
        ms.append((time.perf_counter() - t0) * 1e3)
    return out, float(np.median(ms))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3, help="timings per problem and approach (median)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    cost_cfg = CostConfig()
    problems, cost_ms = [], []
    for _ in range(args.problems + 3):
        (prob, touches), ms = _timed(make_problem, rng, cost_cfg)
        problems.append((prob, touches))
        cost_ms.append(ms)
    problems, cost_ms = problems[3:], cost_ms[3:]  # the first ones compile warp kernels

    ours = AssignConfig()
    variants = {
        "hungarian": AssignConfig(mask_aware=False),
        "ours": ours,
        "cpsat_full": AssignConfig(use_relaxation_bound=False),
        "exhaustive": AssignConfig(candidates_per_subsegment=0, max_label_distance_m=math.inf, max_subset_size=8),
    }
    warm = cp_model.CpModel()  # CP-SAT's first solve in a process pays a one-off set-up
    warm.minimize(warm.new_bool_var(""))
    cp_model.CpSolver().solve(warm)
    for cfg in variants.values():
        for prob, _ in problems[:5]:
            assign(prob, cfg)
    times = {k: [] for k in [*variants, "reference"]}
    costs = {k: [] for k in times}
    statuses: dict[str, list[float]] = {}
    ref_vars = []
    for prob, touches in problems:
        for name, cfg in variants.items():
            r, ms = _timed(assign, prob, cfg, repeats=args.repeats)
            times[name].append(ms)
            costs[name].append(r.cost)
            if name == "ours":
                statuses.setdefault(r.status.value, []).append(ms)
        (c, nv), ms = _timed(reference_assign, prob, touches, repeats=args.repeats)
        times["reference"].append(ms)
        costs["reference"].append(c)
        ref_vars.append(nv)

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs visible; "
          f"python {platform.python_version()}, ortools CP-SAT, scipy linear_sum_assignment")
    counts = np.array([p.num_labels for p, _ in problems])
    splits = np.array([(p.subsegment_counts() >= 2).sum() for p, _ in problems])
    print(f"{len(problems)} problems: Q={Q}, labels {counts.min()}-{counts.max()} (median {np.median(counts):.0f}), "
          f"split predictions {splits.min()}-{splits.max()} (median {np.median(splits):.0f})")
    print(f"cost matrices (build_problem, CPU warp raster 128x64): median {np.median(cost_ms):.1f} ms")
    base = np.median(times["reference"])
    print(f"\n{'approach':<14}{'median ms':>10}{'p99 ms':>10}{'mean ms':>10}{'max ms':>10}{'ref/x':>8}")
    for name, t in times.items():
        t = np.array(t)
        print(f"{name:<14}{np.median(t):>10.2f}{np.percentile(t, 99):>10.2f}{t.mean():>10.2f}{t.max():>10.2f}"
              f"{base / np.median(t):>8.1f}")
    paths = ", ".join(f"{k} {len(v)} (median {np.median(v):.2f} ms, max {max(v):.2f})" for k, v in statuses.items())
    print(f"\nours, by solve path: {paths}")
    ex, ou = np.array(costs["exhaustive"]), np.array(costs["ours"])
    worse = ou > ex + 1e-6
    print(f"ours vs exhaustive optimum: equal in {(~worse).sum()}/{len(ex)}; "
          f"mean excess where worse {np.mean((ou - ex)[worse]) if worse.any() else 0:.4f} cost units")
    print(f"reference program: median {np.median(ref_vars):.0f} variables (max {max(ref_vars)}); "
          f"its optimum is lower than ours (uncapped one-to-one) in "
          f"{(np.array(costs['reference']) < ou - 1e-6).sum()}/{len(ou)} problems")

    # one training step's worth: 4 samples x 6 decoder layers, serial vs a thread pool
    batch = [p for p, _ in problems[:24]]
    with ThreadPoolExecutor(args.threads) as pool:
        assign_batch(batch, ours, pool)
        serial = np.median([_timed(lambda: [assign(p, ours) for p in batch])[1] for _ in range(5)])
        pooled = np.median([_timed(assign_batch, batch, ours, pool)[1] for _ in range(5)])
    print(f"\n24 problems (4 samples x 6 layers): serial {serial:.1f} ms, {args.threads} threads {pooled:.1f} ms")


if __name__ == "__main__":
    main()
