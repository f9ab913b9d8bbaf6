"""Hybrid one-to-one / one-to-many assignment of predictions to (pseudo-)labels.

Paper Sec. 3.2 and Supp. Sec. 8. Prediction i takes nothing, one label j (one-to-one,
cost o2o[i, j], the mask ignored) or, when its unmasked part splits into k >= 2
subsegments, a set J of k labels of one class (one-to-many; cost: the optimal local
matching of its subsegments to J under the subsegment costs). Every label is assigned
exactly once, every prediction at most once, at minimum total cost. Where labels
outnumber predictions the rest stay unassigned: each costs a penalty above any
difference in matching cost, so the number of assigned labels is maximised first.

Candidate subsets J of prediction i (k subsegments): one class, |J| = k <= max_subset_size,
built from each subsegment's candidates_per_subsegment nearest labels of that class
within max_label_distance_m (overlap_distance), kept when the optimal local matching
pairs every label with a subsegment within that distance.

Solution, exact over the candidate set (mapping.train.assign.program):
1. Costs become integers, round(cost * scale); Hungarian and CP-SAT solve the same
   integer program, so their optima agree exactly. scale is cost_scale unless the costs are
   so large that totals could leave the exact range (program.integer_scale: then the largest
   power of two that keeps every |scaled cost| <= 2^31), so any finite cost is safe.
2. Hungarian (scipy) of labels against predictions plus one dummy "unassigned" column
   per label. With no candidate subset (in particular when no prediction has more than
   one subsegment, the paper's fast path) it is the optimum.
3. A lower bound from an assignment relaxation in which each subsegment takes a label on
   its own (one more Hungarian solve). When its optimum is a hybrid solution it is the
   optimum; otherwise its dual fixes to 0 every variable whose reduced cost exceeds
   the gap to the best known solution.
4. What the bound leaves is usually a handful of candidate subsets: an exact search over
   their disjoint combinations, each completed by the Hungarian algorithm and pruned by
   bound + reduced costs (program.enumerate_subsets), up to enumeration_limit
   completions; past it, CP-SAT (one worker, fixed seed, deterministic time limit, the
   best known solution as hint) on the variables left.

time_limit_s bounds the wall clock of the whole call (assign, or assign_batch for all its
problems), from entry to return: the search and CP-SAT stop when it passes (CP-SAT gets the
time left after building its model) and a problem not solved by then keeps the best
solution known (the Hungarian one at least), with status TIME_LIMIT.

cap_o2o_of_splittable=False reproduces the reference implementation's program, where a
prediction that can split may also take any number of one-to-one labels (its extra
matches are reported in AssignmentResult.o2o_extra); step 3 does not apply there.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from mapping.train.assign import program as lp
from mapping.train.assign.config import AssignConfig
from mapping.train.assign.problem import AssignmentProblem
from mapping.train.assign.program import Candidates, Deadline, Solution, SolveStatus

__all__ = ["AssignmentResult", "SolveStatus", "assign", "assign_batch", "candidate_subsets", "objective"]


@dataclass(frozen=True)
class AssignmentResult:
    """The assignment of one sample and decoder layer."""

    o2o: np.ndarray  # (Q,) int64 label matched one-to-one, -1 if none
    o2m: tuple[tuple[int, ...], ...]  # (Q,) o2m[i][s]: label matched to subsegment s of prediction i; () if none
    # cap off only: further (prediction, label) one-to-one matches; a prediction may then also
    # hold o2o and o2m at once (the reference implementation's program)
    o2o_extra: tuple[tuple[int, int], ...]
    unassigned: tuple[int, ...]  # labels no prediction takes (more labels than predictions)
    cost: float  # total matching cost in cost units (unscaled), unassigned labels excluded
    status: SolveStatus

    def label_groups(self) -> tuple[tuple[int, ...], ...]:
        """(Q,) every label assigned to each prediction (the union rendered for the Dice loss)."""
        groups = [((int(j),) if j >= 0 else ()) + self.o2m[i] for i, j in enumerate(self.o2o)]
        for i, j in self.o2o_extra:
            groups[i] = groups[i] + (j,)
        return tuple(groups)

    @property
    def matched(self) -> np.ndarray:
        """(Q,) bool: the prediction has at least one label."""
        return (self.o2o >= 0) | np.array([len(g) > 0 for g in self.o2m], dtype=bool)


def problem_scale(problem: AssignmentProblem, cfg: AssignConfig) -> float:
    """Integer cost units per unit of cost for this problem (cfg.cost_scale unless its costs are huge)."""
    big = max([float(np.abs(c).max()) for c in (problem.o2o_cost, problem.sub_cost) if c.size] + [0.0])
    return lp.integer_scale(big, cfg.cost_scale)


def candidate_subsets(problem: AssignmentProblem, cfg: AssignConfig, sub: np.ndarray | None = None) -> Candidates:
    """The bounded one-to-many candidates of a problem under cfg (sub: the scaled sub_cost, if at hand)."""
    return lp.candidate_subsets(
        problem,
        lp.scaled(problem.sub_cost, problem_scale(problem, cfg)) if sub is None else sub,
        cfg.max_subset_size,
        cfg.candidates_per_subsegment,
        cfg.max_label_distance_m,
    )


def objective(problem: AssignmentProblem, result: AssignmentResult, cfg: AssignConfig) -> int:
    """The integer program's objective of a result (scaled costs, candidates' local matchings, unassigned
    penalties): what every exact solver of the program minimises, so equal optima compare equal."""
    if problem.num_labels == 0:
        return 0
    scale = problem_scale(problem, cfg)
    o2o, sub = lp.scaled(problem.o2o_cost, scale), lp.scaled(problem.sub_cost, scale)
    cands = candidate_subsets(problem, cfg, sub) if cfg.mask_aware else Candidates.none()
    _, starts = lp.subsegment_starts(problem)
    total = lp.unassigned_penalty(o2o, cands, problem.num_labels) * len(result.unassigned)
    total += sum(int(o2o[i, j]) for i, j in enumerate(result.o2o) if j >= 0)
    total += sum(int(o2o[i, j]) for i, j in result.o2o_extra)
    total += sum(int(sub[starts[i] + s, j]) for i, js in enumerate(result.o2m) for s, j in enumerate(js))
    return int(total)


def _result(problem: AssignmentProblem, sol: Solution, status: SolveStatus, cands: Candidates) -> AssignmentResult:
    q = problem.num_predictions
    o2o = np.full(q, -1, dtype=np.int64)
    extra, unassigned, cost = [], [], 0.0
    for j, i in enumerate(sol.col):
        if i < 0:
            continue  # covered by a chosen subset
        if i >= q:
            unassigned.append(j)
        elif o2o[i] < 0:
            o2o[i] = j
            cost += problem.o2o_cost[i, j]
        else:
            extra.append((int(i), j))
            cost += problem.o2o_cost[i, j]
    o2m: list[tuple[int, ...]] = [()] * q
    _, starts = lp.subsegment_starts(problem)
    for n in sol.chosen:
        i = int(cands.pred[n])
        o2m[i] = cands.labels[n]
        cost += float(sum(problem.sub_cost[starts[i] + s, j] for s, j in enumerate(cands.labels[n])))
    return AssignmentResult(o2o, tuple(o2m), tuple(sorted(extra)), tuple(unassigned), float(cost), status)


def assign(problem: AssignmentProblem, cfg: AssignConfig, deadline: Deadline | None = None) -> AssignmentResult:
    """Optimal assignment of one sample and decoder layer (see the module docstring).

    deadline: when the call must return (default: cfg.time_limit_s from now)."""
    out = _solve_or_defer(problem, cfg, Deadline.after(cfg.time_limit_s) if deadline is None else deadline)
    return out() if callable(out) else out


def _solve_or_defer(
    problem: AssignmentProblem, cfg: AssignConfig, deadline: Deadline
) -> AssignmentResult | Callable[[], AssignmentResult]:
    """Steps 1-3 and the exact search; what is left for CP-SAT comes back as a call to make."""
    q, g = problem.o2o_cost.shape
    if g == 0:
        return AssignmentResult(np.full(q, -1, dtype=np.int64), ((),) * q, (), (), 0.0, SolveStatus.EMPTY)
    if g > lp.MAX_LABELS:
        raise ValueError(f"assignment: at most {lp.MAX_LABELS} labels per sample, got {g}")
    scale = problem_scale(problem, cfg)
    o2o, sub = lp.scaled(problem.o2o_cost, scale), lp.scaled(problem.sub_cost, scale)
    cands = candidate_subsets(problem, cfg, sub) if cfg.mask_aware else Candidates.none()
    big = lp.unassigned_penalty(o2o, cands, g)
    table = lp.label_table(o2o, big)
    hung = Solution(lp.hungarian(table), ())
    if len(cands.pred) == 0:
        return _result(problem, hung, SolveStatus.HUNGARIAN, cands)
    if deadline.passed():
        return _result(problem, hung, SolveStatus.TIME_LIMIT, cands)

    def cpsat(keep_x, keep_y, hint, capped):
        def solve() -> AssignmentResult:  # deferred: the limit may have passed by the time it runs
            if deadline.passed():
                return _result(problem, hint, SolveStatus.TIME_LIMIT, cands)
            args = (problem, table, cands, keep_x, keep_y, hint, capped, cfg.deterministic_time_limit, deadline)
            return _result(problem, *lp.solve_cpsat(*args), cands)

        return solve

    everything = np.ones(table.shape, dtype=bool), np.ones(len(cands.pred), dtype=bool)
    if not cfg.cap_o2o_of_splittable:  # the reference's program: no bound applies, everything to CP-SAT
        return cpsat(*everything, hung, False)
    if not cfg.use_relaxation_bound:
        return cpsat(*everything, hung, True)
    relax = lp.relaxation_bound(problem, table, sub, cands, big)
    if relax.solution is not None:
        return _result(problem, relax.solution, SolveStatus.RELAXATION, cands)
    hint, upper = lp.upper_bound(table, cands, relax, hung.col, deadline)
    gap = upper - relax.bound
    assert gap >= 0, (upper, relax.bound)
    if gap == 0:
        return _result(problem, hint, SolveStatus.RELAXATION, cands)
    if deadline.passed():
        return _result(problem, hint, SolveStatus.TIME_LIMIT, cands)
    # reduced costs under the relaxation's dual are >= 0; a variable above the gap is 0 in every optimum
    reduced_x = table - relax.u[None, :] - relax.v[:, None]
    reduced_y = lp.reduced_subset_costs(cands, relax)
    assert reduced_x.min() >= 0 and reduced_y.min() >= 0, "relaxation dual infeasible for the hybrid program"
    if cfg.enumeration_limit > 0:
        limit = cfg.enumeration_limit
        found, proven = lp.enumerate_subsets(table, cands, reduced_y, relax.bound, hint, upper, limit, deadline)
        if found is not None:
            return _result(problem, found, SolveStatus.ENUMERATED if proven else SolveStatus.TIME_LIMIT, cands)
    return cpsat(reduced_x <= gap, reduced_y <= gap, hint, True)


def assign_batch(
    problems: Sequence[AssignmentProblem],
    cfg: AssignConfig,
    executor: ThreadPoolExecutor | None = None,
    deadline: Deadline | None = None,
) -> list[AssignmentResult]:
    """assign() for every (sample, decoder layer) problem; results in input order.

    The host steps (numpy, scipy: they hold the GIL) run one problem after the other; the
    CP-SAT solves left over run concurrently on the executor (or a pool of
    cfg.num_threads), since CP-SAT releases the GIL while solving. Each solve is
    single-threaded and seeded, so the results do not depend on scheduling (unless the
    wall-clock limit, cfg.time_limit_s for the whole batch by default, cuts a search).
    """
    deadline = Deadline.after(cfg.time_limit_s) if deadline is None else deadline
    out = [_solve_or_defer(p, cfg, deadline) for p in problems]
    pending = [k for k, r in enumerate(out) if callable(r)]
    if len(pending) > 1 and (executor is not None or cfg.num_threads > 1):
        if executor is None:
            with ThreadPoolExecutor(max_workers=cfg.num_threads) as pool:
                solved = list(pool.map(lambda k: out[k](), pending))
        else:
            solved = list(executor.map(lambda k: out[k](), pending))
    else:
        solved = [out[k]() for k in pending]
    for k, r in zip(pending, solved):
        out[k] = r
    return out


