"""The batched assignment (assign.batched, with the host path for the problems it leaves) reaches
CP-SAT's optimum of the same integer program, on random problems including degenerate ones.

The default suite runs a fast subset; the full >= 1000 problems are marked slow."""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

import numpy as np
import pytest

from mapping.train.assign import AssignConfig, assign
from mapping.train.assign.batched import solve_batch
from mapping.train.assign.checks import KINDS, batched_objectives, cpsat_objective, random_problem
from mapping.train.assign.problem import ProblemBatch

CONFIGS = {
    "default": AssignConfig(),  # top-3 labels per subsegment within 5 m
    "wide": AssignConfig(candidates_per_subsegment=4, max_label_distance_m=math.inf, max_subset_size=3),
}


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
