import itertools
import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from mapping.train.assign import program as lp
from mapping.train.assign import AssignConfig, AssignmentProblem, CostConfig, SolveStatus, assign, assign_batch, candidate_subsets
from mapping.train.assign.costs import build_problem

SCALE = 1e4
# every same-class subset is a candidate: the program brute force enumerates
EXHAUSTIVE = AssignConfig(candidates_per_subsegment=0, max_label_distance_m=math.inf, max_subset_size=4)


def _problem(rng, q, g, counts, num_classes=2, cheap_subsegments=True):
    """Random problem with costs on the integer grid (1 / SCALE), so rounding is exact."""
    s = int(sum(counts))
    o2o = rng.integers(-20_000, 100_000, size=(q, g)) / SCALE
    lo, hi = (-20_000, 40_000) if cheap_subsegments else (200_000, 300_000)
    sub = rng.integers(lo, hi, size=(s, g)) / SCALE
    return AssignmentProblem(
        o2o_cost=o2o,
        label_classes=rng.integers(0, num_classes, size=g).astype(np.int64),
        sub_owner=np.repeat(np.arange(q), counts).astype(np.int64),
        sub_cost=sub,
        sub_distance=np.zeros((s, g)),
    )


def _brute_force(p: AssignmentProblem) -> tuple[int, float]:
    """(labels left unassigned, cost) of the best capped hybrid assignment, by enumeration."""
    q, g = p.o2o_cost.shape
    counts = p.subsegment_counts()
    starts = np.cumsum(counts) - counts
    best = [(g + 1, math.inf)]

    def local(i, labels):
        rows = starts[i] + np.arange(counts[i])
        return min(sum(p.sub_cost[r, j] for r, j in zip(rows, perm)) for perm in itertools.permutations(labels))

    def rec(i, free, cost):
        if i == q:
            best[0] = min(best[0], (len(free), cost))
            return
        rec(i + 1, free, cost)
        for j in free:
            rec(i + 1, free - {j}, cost + p.o2o_cost[i, j])
        k = counts[i]
        if k >= 2:
            for labels in itertools.combinations(sorted(free), k):
                if len({int(p.label_classes[j]) for j in labels}) == 1:
                    rec(i + 1, free - set(labels), cost + local(i, labels))

    rec(0, frozenset(range(g)), 0.0)
    return best[0]


def _check_valid(p: AssignmentProblem, r, capped=True):
    q, g = p.o2o_cost.shape
    counts = p.subsegment_counts()
    taken = [j for j in r.o2o if j >= 0] + [j for js in r.o2m for j in js] + [j for _, j in r.o2o_extra]
    assert sorted(taken + list(r.unassigned)) == list(range(g))  # every label exactly once
    for i in range(q):
        if r.o2m[i]:
            assert r.o2o[i] < 0 or not capped
            assert len(r.o2m[i]) == counts[i] >= 2
            assert len({int(p.label_classes[j]) for j in r.o2m[i]}) == 1
    if capped:
        assert not r.o2o_extra


# the three ways the program left after the fast paths is solved: exact search over the
# subsets the bound leaves, CP-SAT on what the bound leaves, CP-SAT on the whole program
SOLVE_PATHS = {
    "enumerate": ({"enumeration_limit": 64}, SolveStatus.ENUMERATED),
    "cpsat_pruned": ({"enumeration_limit": 0}, SolveStatus.OPTIMAL),
    "cpsat_full": ({"use_relaxation_bound": False}, SolveStatus.OPTIMAL),
}


@pytest.mark.parametrize("path", list(SOLVE_PATHS))
def test_optimal_against_brute_force(rng, path):
    overrides, last_status = SOLVE_PATHS[path]
    bound = overrides.get("use_relaxation_bound", True)
    cfg = AssignConfig(**{**EXHAUSTIVE.__dict__, **overrides})
    statuses = set()
    for _ in range(60):
        q, g = int(rng.integers(1, 5)), int(rng.integers(1, 6))
        counts = rng.integers(0, 4, size=q)
        p = _problem(rng, q, g, counts)
        r = assign(p, cfg)
        _check_valid(p, r)
        missing, cost = _brute_force(p)
        assert len(r.unassigned) == missing
        assert r.cost == pytest.approx(cost, abs=1e-9)  # integer grid costs: exact optimum
        statuses.add(r.status)
        cands = candidate_subsets(p, cfg)
        if len(cands.pred) and missing == 0:  # the relaxation bounds the optimum from below
            o2o, sub = (np.rint(c * SCALE).astype(np.int64) for c in (p.o2o_cost, p.sub_cost))
            big = lp.unassigned_penalty(o2o, cands, p.num_labels)
            lower = lp.relaxation_bound(p, lp.label_table(o2o, big), sub, cands, big).bound
            assert lower <= round(cost * SCALE)
    # the instances exercise every path
    assert {SolveStatus.HUNGARIAN, last_status} | ({SolveStatus.RELAXATION} if bound else set()) <= statuses


def test_relaxation_proves_optimality_when_it_can(rng):
    # more predictions than labels (as in training); subsets either do not pay or are the
    # obvious choice: the relaxation's optimum is then a hybrid solution, no CP-SAT needed
    for cheap in (False, True):
        statuses = []
        for _ in range(20):
            p = _problem(rng, 7, 4, rng.integers(2, 4, size=7), cheap_subsegments=cheap)
            r = assign(p, EXHAUSTIVE)
            assert r.cost == pytest.approx(_brute_force(p)[1], abs=1e-9)
            statuses.append(r.status)
        assert SolveStatus.RELAXATION in statuses


def test_hungarian_fast_path_equals_cpsat(rng):
    for _ in range(20):
        q, g = int(rng.integers(2, 8)), int(rng.integers(1, 10))
        p = _problem(rng, q, g, rng.integers(0, 2, size=q))  # at most one subsegment each
        r = assign(p, AssignConfig())
        assert r.status == SolveStatus.HUNGARIAN
        o2o = np.rint(p.o2o_cost * SCALE).astype(np.int64)
        none = lp.Candidates.none()
        table = lp.label_table(o2o, lp.unassigned_penalty(o2o, none, g))
        hung = lp.Solution(lp.hungarian(table), ())
        keep = np.ones(table.shape, dtype=bool)
        sat, status = lp.solve_cpsat(p, table, none, keep, np.zeros(0, bool), hung, True, 1.0, lp.Deadline.after(5.0))
        assert status == SolveStatus.OPTIMAL
        assert table[np.arange(g), sat.col].sum() == table[np.arange(g), hung.col].sum()
        assert len(r.unassigned) == max(0, g - q)


def test_time_limit_still_gives_a_valid_assignment(rng):
    p = _problem(rng, 30, 12, rng.integers(0, 4, size=30))
    cfg = AssignConfig(candidates_per_subsegment=0, max_label_distance_m=math.inf, use_relaxation_bound=False,
                       deterministic_time_limit=1e-9)
    r = assign(p, cfg)
    assert r.status in (SolveStatus.FEASIBLE, SolveStatus.FALLBACK, SolveStatus.OPTIMAL)
    _check_valid(p, r)
    assert r.cost >= assign(p, AssignConfig(candidates_per_subsegment=0, max_label_distance_m=math.inf)).cost - 1e-9


def test_huge_finite_costs_are_scaled_safely(rng):
    # costs near 1e15: x cost_scale 1e4 would pass int64 (9.2e18); the scale drops to a power of two
    # that keeps every total exact instead, and the assignment is still optimal in the real costs
    assert lp.integer_scale(10.0, 1e4) == 1e4 and lp.integer_scale(1e15, 1e4) == 2.0**-19
    for _ in range(15):
        q, g = int(rng.integers(2, 5)), int(rng.integers(1, 5))
        p = _problem(rng, q, g, rng.integers(0, 3, size=q), num_classes=1)
        huge = AssignmentProblem(p.o2o_cost * 1e15, p.label_classes, p.sub_owner, p.sub_cost * 1e15, p.sub_distance)
        r = assign(huge, EXHAUSTIVE)
        _check_valid(huge, r)
        missing, cost = _brute_force(huge)
        assert len(r.unassigned) == missing
        assert r.cost == pytest.approx(cost, rel=1e-9)
    with pytest.raises(ValueError, match="finite"):
        lp.integer_scale(math.inf, 1e4)


def test_time_limit_bounds_the_whole_assignment(rng, monkeypatch):
    # the limit runs from the call's start: CP-SAT gets what is left after the steps before it, a
    # batch shares one limit, and once it has passed the best known solution (Hungarian) comes back
    now = [0.0]
    clock = lambda: now[0]  # noqa: E731
    seen = []
    real = lp.solve_cpsat

    def spy(*args):
        seen.append(args[-1].left())
        out = real(*args)
        now[0] += 1.0  # each solve "takes" a second
        return out

    monkeypatch.setattr(lp, "solve_cpsat", spy)
    cfg = AssignConfig(candidates_per_subsegment=0, max_label_distance_m=math.inf, use_relaxation_bound=False,
                       time_limit_s=2.5, num_threads=1)  # fmt: skip
    problems = [_problem(rng, 6, 5, rng.integers(2, 4, size=6)) for _ in range(3)]
    deadline = lp.Deadline.after(cfg.time_limit_s, clock)
    now[0] = 0.5  # spent before the first solve (costs, candidates)
    results = assign_batch(problems, cfg, deadline=deadline)
    assert seen == [2.0, 1.0]
    assert [r.status for r in results][:2] != [SolveStatus.TIME_LIMIT] * 2 and results[2].status == SolveStatus.TIME_LIMIT
    for p, r in zip(problems, results):
        _check_valid(p, r)
    late = assign(problems[0], cfg, lp.Deadline(now[0] - 1.0, clock))
    assert late.status == SolveStatus.TIME_LIMIT and len(seen) == 2  # no solve started past the limit
    _check_valid(problems[0], late)


def test_degenerate_inputs(rng):
    # no labels
    none = np.zeros((3, 0))
    p = AssignmentProblem(none, np.zeros(0, np.int64), np.array([0, 0, 2]), none, none)
    r = assign(p, AssignConfig())
    assert r.status == SolveStatus.EMPTY and np.all(r.o2o == -1) and r.o2m == ((),) * 3 and r.cost == 0
    # all predictions masked: no subsegment anywhere, one-to-one only
    p = _problem(rng, 3, 2, [0, 0, 0])
    r = assign(p, AssignConfig())
    assert r.status == SolveStatus.HUNGARIAN and sorted(j for j in r.o2o if j >= 0) == [0, 1]
    # infeasible sizes: 3 subsegments but only 2 labels of the class, and 5 subsegments > cap
    p = _problem(rng, 2, 3, [3, 5], num_classes=1)
    p = AssignmentProblem(p.o2o_cost, np.array([0, 0, 1]), p.sub_owner, p.sub_cost, p.sub_distance)
    r = assign(p, EXHAUSTIVE)
    assert r.status == SolveStatus.HUNGARIAN and r.o2m == ((), ())
    assert len(r.unassigned) == 1  # 3 labels, 2 predictions, no subset possible
    # more labels than predictions, but a split prediction can take two of them
    p = _problem(rng, 2, 4, [2, 0], num_classes=1)
    r = assign(p, EXHAUSTIVE)
    _check_valid(p, r)
    assert len(r.o2m[0]) == 2 and len(r.unassigned) == 1


def test_problem_validation():
    with pytest.raises(ValueError, match="label_classes"):
        AssignmentProblem(np.zeros((2, 3)), np.zeros(2, np.int64), np.zeros(0, np.int64), *[np.zeros((0, 3))] * 2)
    with pytest.raises(ValueError, match="sub_owner"):
        AssignmentProblem(np.zeros((2, 1)), np.zeros(1, np.int64), np.array([1, 0]), np.zeros((2, 1)), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="o2o_cost"):
        AssignmentProblem(np.full((1, 1), np.inf), np.zeros(1, np.int64), np.zeros(0, np.int64), *[np.zeros((0, 1))] * 2)
    with pytest.raises(ValueError, match="max_subset_size"):
        AssignConfig(max_subset_size=1)


def test_spatial_bound_and_size_cap(rng):
    p = _problem(rng, 1, 4, [2], num_classes=1)
    dist = np.array([[0.5, 9.0, 1.0, 2.0], [9.0, 0.4, 1.5, 8.0]])  # label 0 near s0, label 1 near s1
    p = AssignmentProblem(p.o2o_cost, p.label_classes, p.sub_owner, p.sub_cost, dist)
    cfg = AssignConfig(candidates_per_subsegment=2, max_label_distance_m=3.0)
    cands = candidate_subsets(p, cfg)
    # s0 candidates {0, 2}, s1 candidates {1, 2}: sets {0,1}, {0,2}, {1,2}, minus those whose
    # optimal local matching puts a label beyond 3 m of its subsegment
    for labels in cands.labels:
        assert all(dist[s, j] <= 3.0 for s, j in enumerate(labels))
        assert set(labels) <= {0, 1, 2}
    assert candidate_subsets(p, AssignConfig(max_subset_size=2)).pred.size > 0
    big = _problem(rng, 1, 6, [5], num_classes=1)
    assert candidate_subsets(big, AssignConfig(max_subset_size=4)).pred.size == 0


def test_uncapped_reference_program_allows_several_o2o(rng):
    # the reference's program leaves one-to-one matches of a splittable prediction uncapped:
    # prediction 0 takes its subset and a one-to-one label on top; the paper's program
    # (capped) must give that label to prediction 1
    p = AssignmentProblem(
        o2o_cost=np.array([[0.1, 0.1, 0.2], [5.0, 5.0, 5.0]]),
        label_classes=np.array([0, 1, 0]),
        sub_owner=np.array([0, 0]),
        sub_cost=np.array([[0.1, 3.0, 3.0], [3.0, 3.0, 0.1]]),
        sub_distance=np.zeros((2, 3)),
    )
    capped = assign(p, EXHAUSTIVE)
    _check_valid(p, capped)
    assert capped.o2m[0] == (0, 2) and capped.o2o[1] == 1
    uncapped = assign(p, AssignConfig(**{**EXHAUSTIVE.__dict__, "cap_o2o_of_splittable": False}))
    _check_valid(p, uncapped, capped=False)
    assert uncapped.o2m[0] == (0, 2) and uncapped.o2o[0] == 1 and uncapped.o2o[1] == -1
    assert uncapped.cost == pytest.approx(0.3) and capped.cost == pytest.approx(5.2)
    assert set(uncapped.label_groups()[0]) == {0, 1, 2}
    # with its subset too expensive it takes every label one-to-one
    p = AssignmentProblem(p.o2o_cost, p.label_classes, p.sub_owner, p.sub_cost + 10.0, p.sub_distance)
    uncapped = assign(p, AssignConfig(**{**EXHAUSTIVE.__dict__, "cap_o2o_of_splittable": False}))
    _check_valid(p, uncapped, capped=False)
    assert uncapped.o2o[0] >= 0 and len(uncapped.o2o_extra) == 2 and uncapped.cost == pytest.approx(0.4)


def test_batch_is_deterministic(rng):
    problems = [_problem(rng, 12, 8, rng.integers(0, 4, size=12)) for _ in range(12)]
    cfg = AssignConfig(candidates_per_subsegment=0, max_label_distance_m=math.inf)
    serial = [assign(p, cfg) for p in problems]
    with ThreadPoolExecutor(4) as pool:
        for run in (assign_batch(problems, cfg), assign_batch(problems, cfg, pool), assign_batch(problems, cfg, pool)):
            for a, b in zip(serial, run):
                assert np.array_equal(a.o2o, b.o2o) and a.o2m == b.o2m and a.cost == b.cost and a.status == b.status


def _line(x0, x1, y, n=20):
    from mapping.conventions import normalize_points

    xy = np.stack([np.linspace(x0, x1, n), np.full(n, y)], 1)
    return torch.tensor(normalize_points(xy), dtype=torch.float32)


def test_end_to_end_fragments_go_to_the_split_prediction(device):
    # a boundary at y = 5 m interrupted by a parked car between x = -2 and 4 m: two label
    # fragments; prediction 0 spans it and splits into two subsegments; the others are elsewhere
    labels = torch.stack([_line(-20, -2, 5.0), _line(4, 20, 5.0), _line(-25, 25, -8.0)])
    label_classes = torch.tensor([2, 2, 0])
    preds = torch.stack([_line(-20.5, 20.5, 5.2), _line(-25, 25, -8.3), _line(-10, 10, 12.0), _line(-28, -5, -1.0)])
    logits = torch.tensor([[-3.0, -3.0, 2.0], [2.0, -3.0, -3.0], [-1.0, -1.0, -1.0], [-2.0, -2.0, -2.0]])
    subsegments = [torch.stack([_line(-20.5, -2.5, 5.2), _line(4.5, 20.5, 5.2)]), None, None, None]
    dev = torch.device(device)
    subsegments = [None if t is None else t.to(dev) for t in subsegments]
    logits, preds, label_classes, labels = (t.to(dev) for t in (logits, preds, label_classes, labels))
    problem = build_problem(logits, preds, label_classes, labels, subsegments, CostConfig())
    r = assign(problem, AssignConfig())
    assert r.status in (SolveStatus.RELAXATION, SolveStatus.ENUMERATED, SolveStatus.OPTIMAL)
    assert r.o2m[0] == (0, 1) and r.o2o[1] == 2 and r.o2o[0] == -1
    plain = assign(problem, AssignConfig(mask_aware=False))
    assert plain.status == SolveStatus.HUNGARIAN and plain.o2m == ((),) * 4
    assert plain.cost > r.cost


def test_hydra_group_composes_to_schema():
    from pathlib import Path

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf
    from hydra.errors import ConfigCompositionException
    from omegaconf.errors import ValidationError

    from mapping.configs import register_configs, to_dataclass

    register_configs()
    conf = str(Path(__file__).resolve().parents[1] / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        # the assign group alone: the root config's other groups belong to other modules
        cfg = compose(overrides=["+assign=default", "assign.max_label_distance_m=inf"])
        a = to_dataclass(cfg.assign, AssignConfig)
        assert a == AssignConfig(max_label_distance_m=math.inf)
        assert a.cost.dice_shape == (128, 64)
        with pytest.raises((ConfigCompositionException, ValidationError)):
            compose(overrides=["+assign=default", "assign.max_subset_sise=3"])
    assert OmegaConf.structured(AssignConfig).cost.cls_weight == 2.0


def test_with_the_mask_split_of_mapping_geometry(device):
    from mapping.conventions import BEV, MASK_SPLIT_SHAPE
    from mapping.geometry import split_by_mask

    dev = torch.device(device)
    labels = torch.stack([_line(-20, -2, 5.0), _line(4, 20, 5.0), _line(-25, 25, -8.0)]).to(dev)
    label_classes = torch.tensor([2, 2, 0], device=dev)
    preds = torch.stack([_line(-20.5, 20.5, 5.2), _line(-25, 25, -8.3), _line(-10, 10, 12.0)]).to(dev)
    logits = torch.tensor([[-3.0, -3.0, 2.0], [2.0, -3.0, -3.0], [-1.0, -1.0, -1.0]], device=dev)
    grid = BEV.with_resolution(60.0 / MASK_SPLIT_SHAPE[0])
    xy = torch.tensor(grid.cell_centres_xy(), device=dev)
    observed = ~((xy[..., 0] > -2) & (xy[..., 0] < 4) & (xy[..., 1] > 2) & (xy[..., 1] < 8))  # a parked car
    split = split_by_mask(preds, torch.zeros(3, dtype=torch.bool, device=dev), observed, normalized=True)
    assert split.num_pieces.tolist() == [2, 1, 1]
    problem = build_problem(logits, preds, label_classes, labels, split, CostConfig())
    r = assign(problem, AssignConfig())
    assert set(r.o2m[0]) == {0, 1} and r.o2o[1] == 2
