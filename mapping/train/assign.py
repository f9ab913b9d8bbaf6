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

Solution, exact over the candidate set (mapping.train.assign_solver):
1. Costs become integers, round(cost * cost_scale); Hungarian and CP-SAT solve the same
   integer program, so their optima agree exactly.
2. Hungarian (scipy) of labels against predictions plus one dummy "unassigned" column
   per label. With no candidate subset (in particular when no prediction has more than
   one subsegment, the paper's fast path) it is the optimum.
3. A lower bound from an assignment relaxation in which each subsegment takes a label on
   its own (one more Hungarian solve). When its optimum is a hybrid solution it is the
   optimum; otherwise its dual fixes to 0 every variable whose reduced cost exceeds
   the gap to the best known solution.
4. What the bound leaves is usually a handful of candidate subsets: an exact search over
   their disjoint combinations, each completed by the Hungarian algorithm and pruned by
   bound + reduced costs (assign_solver.enumerate_subsets), up to enumeration_limit
   completions; past it, CP-SAT (one worker, fixed seed, deterministic time limit, the
   best known solution as hint) on the variables left.

cap_o2o_of_splittable=False reproduces the reference implementation's program, where a
prediction that can split may also take any number of one-to-one labels (its extra
matches are reported in AssignmentResult.o2o_extra); step 3 does not apply there.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from mapping.configs import register_group
from mapping.train import assign_solver as lp
from mapping.train.assign_solver import Candidates, Solution, SolveStatus
from mapping.train.costs import AssignmentProblem, CostConfig

__all__ = ["AssignConfig", "AssignmentResult", "SolveStatus", "assign", "assign_batch", "candidate_subsets"]


@dataclass
class AssignConfig:
    """Schema of the Hydra group `assign`."""

    mask_aware: bool = True  # False: plain one-to-one Hungarian on c_o2o
    cost: CostConfig = field(default_factory=CostConfig)
    cost_scale: float = 1e4  # integer cost units per unit of cost
    max_subset_size: int = 4  # predictions with more subsegments take no one-to-many match
    candidates_per_subsegment: int = 3  # nearest labels per subsegment; 0: every label of the class
    max_label_distance_m: float = 5.0  # overlap_distance bound; .inf: no spatial bound
    cap_o2o_of_splittable: bool = True  # paper: x_i + y_i <= 1 for every prediction
    use_relaxation_bound: bool = True  # step 3 (exact); False: the whole program goes to CP-SAT
    enumeration_limit: int = 64  # step 4 by exact search up to this many Hungarian completions; 0: always CP-SAT
    deterministic_time_limit: float = 1.0  # CP-SAT deterministic seconds (reproducible)
    time_limit_s: float = 2.0  # CP-SAT wall-clock safety net
    num_threads: int = 4  # samples solved concurrently by assign_batch
    # a prediction with one observed piece may take a label touching the observed border through that piece
    # as a one-to-many match (the paper's |S| = |J| = 1; no point L1): mapping.train.masked_o2o. False: the
    # former program, where such a prediction is matched whole and its point L1 shrinks it onto the piece
    single_piece_o2m: bool = True

    def __post_init__(self) -> None:
        if not self.cost_scale > 0:
            raise ValueError(f"assign.cost_scale must be > 0, got {self.cost_scale}")
        if self.max_subset_size < 2 and self.mask_aware:
            raise ValueError(f"assign.max_subset_size must be >= 2, got {self.max_subset_size}")
        if self.candidates_per_subsegment < 0:
            raise ValueError(f"assign.candidates_per_subsegment must be >= 0, got {self.candidates_per_subsegment}")
        if not self.max_label_distance_m > 0:
            raise ValueError(f"assign.max_label_distance_m must be > 0, got {self.max_label_distance_m}")
        if not (self.deterministic_time_limit > 0 and self.time_limit_s > 0):
            raise ValueError("assign.deterministic_time_limit and assign.time_limit_s must be > 0")
        if self.enumeration_limit < 0:
            raise ValueError(f"assign.enumeration_limit must be >= 0, got {self.enumeration_limit}")
        if self.num_threads < 1:
            raise ValueError(f"assign.num_threads must be >= 1, got {self.num_threads}")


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


def _scaled(cost: np.ndarray, scale: float) -> np.ndarray:
    return np.rint(cost * scale).astype(np.int64)


def candidate_subsets(problem: AssignmentProblem, cfg: AssignConfig, sub: np.ndarray | None = None) -> Candidates:
    """The bounded one-to-many candidates of a problem under cfg (sub: the scaled sub_cost, if at hand)."""
    return lp.candidate_subsets(
        problem,
        _scaled(problem.sub_cost, cfg.cost_scale) if sub is None else sub,
        cfg.max_subset_size,
        cfg.candidates_per_subsegment,
        cfg.max_label_distance_m,
    )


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


def assign(problem: AssignmentProblem, cfg: AssignConfig) -> AssignmentResult:
    """Optimal assignment of one sample and decoder layer (see the module docstring)."""
    out = _solve_or_defer(problem, cfg)
    return out() if callable(out) else out


def _solve_or_defer(problem: AssignmentProblem, cfg: AssignConfig) -> AssignmentResult | Callable[[], AssignmentResult]:
    """Steps 1-3 and the exact search; what is left for CP-SAT comes back as a call to make."""
    q, g = problem.o2o_cost.shape
    if g == 0:
        return AssignmentResult(np.full(q, -1, dtype=np.int64), ((),) * q, (), (), 0.0, SolveStatus.EMPTY)
    o2o = _scaled(problem.o2o_cost, cfg.cost_scale)
    sub = _scaled(problem.sub_cost, cfg.cost_scale)
    cands = candidate_subsets(problem, cfg, sub) if cfg.mask_aware else Candidates.none()
    big = lp.unassigned_penalty(o2o, cands, g)
    table = lp.label_table(o2o, big)
    hung = Solution(lp.hungarian(table), ())
    if len(cands.pred) == 0:
        return _result(problem, hung, SolveStatus.HUNGARIAN, cands)
    limits = (cfg.deterministic_time_limit, cfg.time_limit_s)

    def cpsat(keep_x, keep_y, hint, capped):
        args = (problem, table, cands, keep_x, keep_y, hint, capped, *limits)
        return lambda: _result(problem, *lp.solve_cpsat(*args), cands)

    everything = np.ones(table.shape, dtype=bool), np.ones(len(cands.pred), dtype=bool)
    if not cfg.cap_o2o_of_splittable:  # the reference's program: no bound applies, everything to CP-SAT
        return cpsat(*everything, hung, False)
    if not cfg.use_relaxation_bound:
        return cpsat(*everything, hung, True)
    relax = lp.relaxation_bound(problem, table, sub, cands, big)
    if relax.solution is not None:
        return _result(problem, relax.solution, SolveStatus.RELAXATION, cands)
    hint, upper = lp.upper_bound(table, cands, relax, hung.col)
    gap = upper - relax.bound
    assert gap >= 0, (upper, relax.bound)
    if gap == 0:
        return _result(problem, hint, SolveStatus.RELAXATION, cands)
    # reduced costs under the relaxation's dual are >= 0; a variable above the gap is 0 in every optimum
    reduced_x = table - relax.u[None, :] - relax.v[:, None]
    reduced_y = lp.reduced_subset_costs(cands, relax)
    assert reduced_x.min() >= 0 and reduced_y.min() >= 0, "relaxation dual infeasible for the hybrid program"
    if cfg.enumeration_limit > 0:
        found = lp.enumerate_subsets(table, cands, reduced_y, relax.bound, hint, upper, cfg.enumeration_limit)
        if found is not None:
            return _result(problem, found, SolveStatus.ENUMERATED, cands)
    return cpsat(reduced_x <= gap, reduced_y <= gap, hint, True)


def assign_batch(
    problems: Sequence[AssignmentProblem], cfg: AssignConfig, executor: ThreadPoolExecutor | None = None
) -> list[AssignmentResult]:
    """assign() for every (sample, decoder layer) problem; results in input order.

    The host steps (numpy, scipy: they hold the GIL) run one problem after the other; the
    CP-SAT solves left over run concurrently on the executor (or a pool of
    cfg.num_threads), since CP-SAT releases the GIL while solving. Each solve is
    single-threaded and seeded, so the results do not depend on scheduling.
    """
    out = [_solve_or_defer(p, cfg) for p in problems]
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


register_group("assign", "mapping.train.assign:AssignConfig")
