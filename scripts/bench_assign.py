"""Benchmark of the mask-aware assignment per sample and decoder layer.

Problems: 50 queries x 20 points; 5-25 pseudo-labels, some of them fragments of one
element interrupted by the mask; 0-8 predictions split into 2-3 subsegments (most of
them predictions of a fragmented element, the rest distractors), others with 0-1
subsegments. Costs come from mapping.train.assign.costs (timed separately).

Timed on the same problems (one AssignmentProblem = one sample and decoder layer):
- hungarian: plain one-to-one training (assign mask_aware=False);
- ours: the default config (bounded subsets, dual bound, exact search over the subsets
  the bound leaves, CP-SAT past enumeration_limit);
- ours_cpsat: the same with the leftover program always handed to CP-SAT (the solver
  before the exact search);
- cpsat_full: the same subsets, the whole program handed to CP-SAT (no relaxation bound);
- exhaustive: the paper's program over every same-class subset (our solver), the
  optimum the bounded candidates are compared with;
- reference_cbc: the published implementation's approach as written (subsets of all
  border-touching labels by itertools.combinations, no cap; a local Hungarian per
  (prediction, subset); the full binary program with x for every pair, y for every
  (splittable prediction, subset), the inf-cost ones fixed to 0 by constraints, and
  uncapped one-to-one matches of splittable predictions) in PuLP + CBC, no time limit,
  one thread (as the reference calls it; PuLP from the `bench` extra);
- reference_cpsat (--reference cpsat): that program in CP-SAT, one worker, no limits.
Then one training step's worth (--step BATCH LAYERS problems): the batched cost pass
(build_problems) against one build_problem per problem, the solve serial and through
assign_batch, and with --step-ms (a plain step from bench_train) the share of the step.

Usage: PYTHONPATH=. python scripts/bench_assign.py [--problems 100] [--seed 0] [--threads 2] [--reference cbc cpsat]
       [--step 2 6] [--step-ms 166.9] [--device cuda] [--out assign.json]
"""

from __future__ import annotations

import argparse
import itertools
import math
import platform
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch
from ortools.sat.python import cp_model
from scipy.optimize import linear_sum_assignment

from benchmarks.harness import device_name, median_time, sample_times, write_json
from mapping.conventions import BEV, NUM_POINTS, normalize_points
from mapping.train.assign import AssignConfig, AssignmentProblem, CostConfig, assign, assign_batch
from mapping.train.assign.costs import build_problem, build_problems, stack_subsegments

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
    inputs = Inputs(
        torch.tensor(np.array(logits)[order], dtype=torch.float32),
        norm(np.array(preds)[order]),
        torch.tensor(classes),
        norm(np.array(labels)),
        [norm(np.array(subs[i])) if len(subs[i]) else None for i in order],
    )
    return inputs, np.array(touches)


@dataclass(frozen=True)
class Inputs:
    """The cost inputs of one synthetic sample (one decoder layer)."""

    logits: torch.Tensor  # (Q, 3)
    points: torch.Tensor  # (Q, L, 2) normalised
    label_classes: torch.Tensor  # (G,)
    label_points: torch.Tensor  # (G, L, 2)
    subsegments: list  # (Q,) (k, L, 2) or None

    def problem(self, cost_cfg: CostConfig) -> AssignmentProblem:
        labels = (self.label_classes, self.label_points)
        return build_problem(self.logits, self.points, *labels, self.subsegments, cost_cfg)

    def to(self, device: torch.device) -> "Inputs":
        subs = [None if t is None else t.to(device) for t in self.subsegments]
        return Inputs(self.logits.to(device), self.points.to(device), self.label_classes.to(device),
                      self.label_points.to(device), subs)  # fmt: skip


def build_step(inputs: list[Inputs], cost_cfg: CostConfig) -> list[AssignmentProblem]:
    """The problems of one training step (every sample x layer) in one batched cost pass."""
    subs, src = [], []
    for p, x in enumerate(inputs):
        points, owner = stack_subsegments(x.subsegments, NUM_POINTS, x.points)
        subs.append(points)
        src.append(owner + p * Q)
    return build_problems(
        torch.stack([x.logits for x in inputs]), torch.stack([x.points for x in inputs]), list(range(len(inputs))),
        [x.label_classes for x in inputs], [x.label_points for x in inputs], torch.cat(subs), torch.cat(src), cost_cfg,
    )  # fmt: skip


def reference_program(problem: AssignmentProblem, touches: np.ndarray):
    """The published implementation's program: (subsets, y costs per (splittable prediction, subset)) or None.

    Subsets: every combination of border-touching labels of one class, of every size from
    2 to the most subsegments any prediction has (itertools.combinations, no cap); the
    cost of (prediction, subset) is the local Hungarian matching of its subsegments to the
    subset, infinite unless the sizes agree.
    """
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
        return None
    o2m = np.full((len(split), len(subsets)), np.inf)
    for p, i in enumerate(split):
        rows = starts[i] + np.arange(counts[i])
        for s, subset in enumerate(subsets):
            if len(subset) == counts[i]:
                local = problem.sub_cost[rows][:, list(subset)]
                lr, lc = linear_sum_assignment(local)
                o2m[p, s] = local[lr, lc].sum()
    return split, subsets, o2m


def reference_assign_cbc(problem: AssignmentProblem, touches: np.ndarray):
    """The reference's assignment as it runs: PuLP + CBC, no time limit -> (cost, #vars).

    x for every (prediction, label), y for every (splittable prediction, subset), the
    inf-cost y fixed to 0; every label exactly once; one-to-one matches capped at one only
    for predictions that cannot split; float costs.
    """
    import pulp  # noqa: PLC0415 (optional: pip install '.[bench]')

    q, g = problem.o2o_cost.shape
    program = reference_program(problem, touches)
    if program is None:
        r, c = linear_sum_assignment(problem.o2o_cost)
        return float(problem.o2o_cost[r, c].sum()), 0
    split, subsets, o2m = program
    lp_ = pulp.LpProblem("assignment", pulp.LpMinimize)
    x = {(i, j): pulp.LpVariable(f"x_{i}_{j}", cat="Binary") for i in range(q) for j in range(g)}
    y = {(p, s): pulp.LpVariable(f"y_{p}_{s}", cat="Binary") for p in range(len(split)) for s in range(len(subsets))}
    covering = [[s for s, sub in enumerate(subsets) if j in sub] for j in range(g)]
    lp_ += pulp.lpSum(float(problem.o2o_cost[i, j]) * v for (i, j), v in x.items()) + pulp.lpSum(
        float(o2m[p, s]) * v for (p, s), v in y.items() if np.isfinite(o2m[p, s])
    )
    for j in range(g):
        by_subset = pulp.lpSum(y[p, s] for p in range(len(split)) for s in covering[j])
        lp_ += pulp.lpSum(x[i, j] for i in range(q)) + by_subset == 1
    split_set = set(split.tolist())
    for i in range(q):
        if i not in split_set:
            lp_ += pulp.lpSum(x[i, j] for j in range(g)) <= 1
    for p, i in enumerate(split):
        lp_ += pulp.lpSum(y[p, s] for s in range(len(subsets))) <= 1
        for j in range(g):
            if covering[j]:
                lp_ += x[i, j] + pulp.lpSum(y[p, s] for s in covering[j]) <= 1
    for (p, s), v in y.items():
        if np.isinf(o2m[p, s]):
            lp_ += v == 0
    status = lp_.solve(pulp.PULP_CBC_CMD(msg=False, threads=1))
    assert pulp.LpStatus[status] == "Optimal", pulp.LpStatus[status]
    return float(pulp.value(lp_.objective)), len(x) + len(y)


def reference_assign_cpsat(problem: AssignmentProblem, touches: np.ndarray, scale: float = 1e4):
    """The same program in CP-SAT (one worker, no limit; integer costs x scale) -> (cost, #vars)."""
    q, g = problem.o2o_cost.shape
    program = reference_program(problem, touches)
    if program is None:
        r, c = linear_sum_assignment(problem.o2o_cost)
        return float(problem.o2o_cost[r, c].sum()), 0
    split, subsets, o2m = program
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


REFERENCE_SOLVERS = {"cbc": reference_assign_cbc, "cpsat": reference_assign_cpsat}


def _timed(fn, *args, repeats: int = 1, device=None):
    """(last result, median ms over repeats, benchmarks.harness): the median damps other processes' noise."""
    out = []
    seconds = sample_times(lambda: out.append(fn(*args)), device, 0, repeats)
    return out[-1], 1e3 * float(np.median(seconds))


def _row(name: str, t, base: float) -> str:
    t = np.asarray(t)
    return (f"{name:<16}{np.median(t):>10.2f}{np.percentile(t, 99):>10.2f}{t.mean():>10.2f}{t.max():>10.2f}"
            f"{base / np.median(t):>9.1f}")  # fmt: skip


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3, help="timings per problem and approach (median)")
    ap.add_argument("--reference", nargs="+", default=["cbc"], choices=list(REFERENCE_SOLVERS),
                    help="solvers of the reference's program: PuLP + CBC as published, CP-SAT as a stand-in")
    ap.add_argument("--ref-repeats", type=int, default=1)
    ap.add_argument("--step", type=int, nargs=2, default=(2, 6), metavar=("BATCH", "LAYERS"),
                    help="problems of one training step: samples x decoder layers")
    ap.add_argument("--device", default="cpu", help="where the step's cost pass runs (the solver is on the host)")
    ap.add_argument("--step-ms", type=float, default=None,
                    help="plain training step time (ms, e.g. from bench_train) for the share of step time")
    ap.add_argument("--out", default=None, help="write the medians as JSON here")
    args = ap.parse_args(argv)  # fmt: skip
    if "cbc" in args.reference:
        try:
            import pulp  # noqa: F401, PLC0415
        except ImportError:
            raise SystemExit("PuLP is not installed: pip install -e '.[bench]' (or --reference cpsat)") from None
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    cost_cfg = CostConfig()
    problems, inputs, cost_ms = [], [], []
    for _ in range(args.problems + 3):
        x, touches = make_problem(rng, cost_cfg)
        prob, ms = _timed(x.problem, cost_cfg)
        problems.append((prob, touches))
        inputs.append(x)
        cost_ms.append(ms)
    problems, inputs, cost_ms = problems[3:], inputs[3:], cost_ms[3:]  # the first ones compile warp kernels

    variants = {
        "hungarian": AssignConfig(mask_aware=False),
        "ours": AssignConfig(),
        "ours_cpsat": AssignConfig(enumeration_limit=0),  # step 4 always by CP-SAT (before the exact search)
        "cpsat_full": AssignConfig(use_relaxation_bound=False),
        "exhaustive": AssignConfig(candidates_per_subsegment=0, max_label_distance_m=math.inf, max_subset_size=8),
    }
    warm = cp_model.CpModel()  # CP-SAT's first solve in a process pays a one-off set-up
    warm.minimize(warm.new_bool_var(""))
    cp_model.CpSolver().solve(warm)
    for cfg in variants.values():
        for prob, _ in problems[:5]:
            assign(prob, cfg)
    refs = {f"reference_{k}": REFERENCE_SOLVERS[k] for k in args.reference}
    for fn in refs.values():
        fn(*problems[0])
    times = {k: [] for k in [*variants, *refs]}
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
        for name, fn in refs.items():
            (c, nv), ms = _timed(fn, prob, touches, repeats=args.ref_repeats)
            times[name].append(ms)
            costs[name].append(c)
        ref_vars.append(nv if refs else 0)

    print(f"machine: {device_name('cpu')}; "
          f"python {platform.python_version()}, ortools CP-SAT, scipy linear_sum_assignment"
          + (f", PuLP {__import__('pulp').__version__} + CBC" if "cbc" in args.reference else ""))  # fmt: skip
    counts = np.array([p.num_labels for p, _ in problems])
    splits = np.array([(p.subsegment_counts() >= 2).sum() for p, _ in problems])
    print(f"{len(problems)} problems: Q={Q}, labels {counts.min()}-{counts.max()} (median {np.median(counts):.0f}), "
          f"split predictions {splits.min()}-{splits.max()} (median {np.median(splits):.0f})")  # fmt: skip
    print(f"cost matrices, one problem at a time (build_problem, CPU warp raster 128x64): "
          f"median {np.median(cost_ms):.1f} ms")  # fmt: skip
    base = np.median(times[next(iter(refs))]) if refs else np.median(times["ours"])
    print(f"\nper sample and decoder layer (solve only; ref/x: speed-up over the first reference)")
    print(f"{'approach':<16}{'median ms':>10}{'p99 ms':>10}{'mean ms':>10}{'max ms':>10}{'ref/x':>9}")
    for name, t in times.items():
        print(_row(name, t, base))
    paths = ", ".join(f"{k} {len(v)} (median {np.median(v):.2f} ms, max {max(v):.2f})" for k, v in statuses.items())
    print(f"\nours, by solve path: {paths}")
    ex, ou = np.array(costs["exhaustive"]), np.array(costs["ours"])
    worse = ou > ex + 1e-6
    print(f"ours vs exhaustive optimum: equal in {(~worse).sum()}/{len(ex)}; "
          f"mean excess where worse {np.mean((ou - ex)[worse]) if worse.any() else 0:.4f} cost units")  # fmt: skip
    same = np.abs(np.array(costs["ours_cpsat"]) - ou) <= 1e-9
    print(f"ours (exact search) vs ours_cpsat: same optimal cost in {same.sum()}/{len(ou)}")
    for name in refs:
        rc = np.array(costs[name])
        # 1e-3: CP-SAT optimises costs rounded to 1e-4 per term, CBC the float costs
        print(f"{name}: median {np.median(ref_vars):.0f} variables (max {max(ref_vars)}); its optimum is lower than "
              f"ours (uncapped one-to-one) in {(rc < ou - 1e-3).sum()}/{len(ou)} problems, higher in "
              f"{(rc > ou + 1e-3).sum()}")  # fmt: skip
    res = {"machine": device_name("cpu"), "device": device_name(args.device), "problems": len(problems),
           "cost_ms_median": float(np.median(cost_ms)), "median_ms": {k: float(np.median(t)) for k, t in times.items()},
           "ours_equal_to_exhaustive": int((~worse).sum()),
           "step": _step(problems, inputs, cost_cfg, variants, times, refs, args)}
    write_json(args.out, res)
    return res


def _step(problems, inputs, cost_cfg, variants, times, refs, args) -> dict:
    """One training step's worth: every sample x layer, costs batched, solved serially and pooled."""
    n = args.step[0] * args.step[1]
    device = torch.device(args.device)
    batch, xs = [p for p, _ in problems[:n]], [x.to(device) for x in inputs[:n]]
    built = 1e3 * median_time(lambda: build_step(xs, cost_cfg), device, 1, 3)
    one_by_one = 1e3 * median_time(lambda: [x.problem(cost_cfg) for x in xs], device, 0, 3)
    ours = variants["ours"]
    with ThreadPoolExecutor(args.threads) as pool:
        assign_batch(batch, ours, pool)
        serial = 1e3 * median_time(lambda: [assign(p, ours) for p in batch], None, 0, 5)
        pooled = 1e3 * median_time(lambda: assign_batch(batch, ours, pool), None, 0, 5)
    print(f"\none step ({args.step[0]} samples x {args.step[1]} layers = {n} problems, costs on {args.device}): "
          f"cost matrices batched "
          f"{built:.1f} ms (one at a time {one_by_one:.1f} ms); solve serial {serial:.1f} ms, "
          f"assign_batch ({args.threads} threads for CP-SAT) {pooled:.1f} ms")  # fmt: skip
    per_step = {name: float(np.sum(t[:n])) for name, t in times.items()}
    line = ", ".join(f"{k} {v:.1f} ms" for k, v in per_step.items() if k in ("hungarian", "ours", *refs))
    print(f"solve time summed over the step's problems: {line}")
    if args.step_ms:
        total = built + pooled
        print(f"share of a {args.step_ms:.1f} ms step: ours (costs + solve) {100 * total / args.step_ms:.1f} %; "
              + ", ".join(f"{k} {100 * (built + per_step[k]) / args.step_ms:.0f} %" for k in refs))  # fmt: skip
    return {"problems": n, "costs_batched_ms": built, "costs_one_by_one_ms": one_by_one, "solve_serial_ms": serial,
            "solve_pooled_ms": pooled, "solve_summed_ms": per_step}


if __name__ == "__main__":
    main()
