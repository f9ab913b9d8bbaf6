"""The batched assignment (assign.batched, with the host path for the problems it leaves) reaches
CP-SAT's optimum of the same integer program, on random problems including degenerate ones.

The default suite runs a fast subset; the full >= 1000 problems are marked slow."""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

import numpy as np
import pytest

from mapping.train.assign import AssignConfig, AssignmentProblem, SolveStatus, assign
from mapping.train.assign.batched import solve_batch
from mapping.train.assign.hybrid import objective
from mapping.train.assign.problem import ProblemBatch

SCALE = 1e4
CONFIGS = {
    "default": AssignConfig(),  # top-3 labels per subsegment within 5 m
    "wide": AssignConfig(candidates_per_subsegment=4, max_label_distance_m=math.inf, max_subset_size=3),
}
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


def batched_objectives(problems, cfg: AssignConfig) -> tuple[list[int], int]:
    """Objective of the batched solution of every problem (batches of equal Q), the host path for those
    it leaves; and how many it left."""
    out: list[int | None] = [None] * len(problems)
    left = 0
    by_q: dict[int, list[int]] = {}
    for k, p in enumerate(problems):
        by_q.setdefault(p.num_predictions, []).append(k)
    for ks in by_q.values():
        sol = solve_batch(ProblemBatch.from_problems([problems[k] for k in ks], cfg.max_subset_size), cfg)
        for row, k in enumerate(ks):
            if bool(sol.needs_host[row]):
                left += 1
                out[k] = objective(problems[k], assign(problems[k], cfg), cfg)
            else:
                out[k] = int(sol.objective[row])
    return out, left


def cpsat_objective(problem: AssignmentProblem, cfg: AssignConfig) -> int:
    whole = dataclasses.replace(cfg, use_relaxation_bound=False, deterministic_time_limit=60.0, time_limit_s=120.0)
    r = assign(problem, whole)
    assert r.status in (SolveStatus.OPTIMAL, SolveStatus.EMPTY, SolveStatus.HUNGARIAN), r.status
    return objective(problem, r, whole)


def _check(count: int, seed: int) -> Counter:
    rng = np.random.default_rng(seed)
    stats: Counter = Counter()
    for name, cfg in CONFIGS.items():
        problems = [random_problem(rng, KINDS[k % len(KINDS)] if k % 3 == 0 else "random") for k in range(count)]
        got, left = batched_objectives(problems, cfg)
        want = [cpsat_objective(p, cfg) for p in problems]
        wrong = [k for k in range(count) if got[k] != want[k]]
        assert not wrong, f"{name}: {len(wrong)} problems off CP-SAT's optimum, e.g. #{wrong[0]}: {got[wrong[0]]} vs {want[wrong[0]]}"
        stats[f"{name}_left_to_host"] += left
        stats[f"{name}_problems"] += count
    return stats


def test_batched_equals_cpsat_on_random_problems():
    stats = _check(80, seed=0)
    assert stats["default_left_to_host"] <= 0.1 * stats["default_problems"]


@pytest.mark.slow
def test_batched_equals_cpsat_on_1200_problems():
    _check(600, seed=1)  # 600 problems under each of the two configs


def test_degenerate_problems_have_the_expected_solution():
    rng = np.random.default_rng(3)
    cfg = AssignConfig()
    problems = [random_problem(rng, kind) for kind in ("no_labels", "all_masked", "more_labels")]
    problems = [dataclasses.replace(p, o2o_cost=p.o2o_cost[:4], sub_owner=p.sub_owner[p.sub_owner < 4],
                                    sub_cost=p.sub_cost[p.sub_owner < 4], sub_distance=p.sub_distance[p.sub_owner < 4])
                if p.num_predictions > 4 else p for p in problems]  # fmt: skip
    for p in problems:
        sol = solve_batch(ProblemBatch.from_problems([p], cfg.max_subset_size), cfg)
        ref = assign(p, cfg)
        assert np.array_equal(sol.o2o[0].numpy(), ref.o2o)  # the same solution, not just the same cost
        assert sol.unassigned[0].sum() == len(ref.unassigned)
        assert sol.statuses()[0] == ref.status
