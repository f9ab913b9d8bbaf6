"""Exactness checks of the batched assignment against CP-SAT, on random problems (tests/test_assign_exact.py,
scripts/bench_train_loop.py's CUDA check).

Costs lie on a 1 / SCALE grid, so integer scaling is exact and ties are common (they test
tie-breaking); subsegment counts include predictions with one piece and with more than
the largest subset size; distances are in [0, 9] m, so the 5 m bound cuts candidates. The
kinds cover the degenerate cases: no labels, every prediction masked, more labels than
predictions, one class only, every prediction split.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mapping.train.assign.batched import solve_batch
from mapping.train.assign.config import AssignConfig
from mapping.train.assign.hybrid import SolveStatus, assign, objective
from mapping.train.assign.problem import AssignmentProblem, ProblemBatch

SCALE = 1e4
KINDS = ("random", "no_labels", "all_masked", "more_labels", "one_class", "all_split")


def random_problem(rng, kind: str) -> AssignmentProblem:
    """Costs on the 1 / SCALE grid (so rounding is exact and ties are common), distances in [0, 9] m."""
    q = int(rng.integers(1, 10))
    g = {"no_labels": 0, "more_labels": q + int(rng.integers(1, 6))}.get(kind, int(rng.integers(1, 12)))
    if kind == "all_masked":
        counts = np.zeros(q, np.int64)
    elif kind == "all_split":
        counts = rng.integers(2, 5, size=q)
    else:
        counts = rng.choice([0, 1, 1, 2, 2, 3, 4, 5], size=q)
    s = int(counts.sum())
    classes = np.zeros(g, np.int64) if kind == "one_class" else rng.integers(0, 3, size=g)
    return AssignmentProblem(
        o2o_cost=rng.integers(-20_000, 120_000, size=(q, g)) / SCALE,
        label_classes=classes.astype(np.int64),
        sub_owner=np.repeat(np.arange(q), counts).astype(np.int64),
        sub_cost=rng.integers(-20_000, 60_000, size=(s, g)) / SCALE,
        sub_distance=np.round(rng.uniform(0.0, 9.0, size=(s, g)), 1),
    )


def batched_objectives(problems, cfg: AssignConfig, device: str = "cpu") -> tuple[list[int], int]:
    """Objective of the batched solution of every problem (batches of equal Q), the host path for those
    it leaves; and how many it left."""
    out: list[int | None] = [None] * len(problems)
    left = 0
    by_q: dict[int, list[int]] = {}
    for k, p in enumerate(problems):
        by_q.setdefault(p.num_predictions, []).append(k)
    for ks in by_q.values():
        sol = solve_batch(ProblemBatch.from_problems([problems[k] for k in ks], cfg.max_subset_size, device), cfg)
        for row, k in enumerate(ks):
            if bool(sol.needs_host[row]):
                left += 1
                out[k] = objective(problems[k], assign(problems[k], cfg), cfg)
            else:
                out[k] = int(sol.objective[row])
    return out, left


def cpsat_objective(problem: AssignmentProblem, cfg: AssignConfig) -> int:
    """The optimum of cfg's program by CP-SAT over the whole program (no bound, generous limits)."""
    whole = dataclasses.replace(cfg, use_relaxation_bound=False, deterministic_time_limit=60.0, time_limit_s=120.0)
    r = assign(problem, whole)
    if r.status not in (SolveStatus.OPTIMAL, SolveStatus.EMPTY, SolveStatus.HUNGARIAN):
        raise RuntimeError(f"CP-SAT did not prove its solution optimal ({r.status.value}): no reference optimum")
    return objective(problem, r, whole)
