"""The integer program behind mapping.train.assign.hybrid: candidates, bounds, Hungarian, CP-SAT.

All costs here are int64 (scaled and rounded by the caller). The label x column table
has one row per label and columns [Q predictions | G dummies]; a dummy column means
"unassigned" and costs `big` for every label.

Lower bound (the assignment relaxation R): every subsegment of a prediction with
candidates becomes a column of its own that may take one label (the pairs some
candidate's local matching uses at the subsegment cost, others at `big`), independently of the other
subsegments and of its prediction's own one-to-one match. Every hybrid solution maps
to an R solution of equal cost, so opt(R) <= opt(hybrid). R is a plain assignment: one
Hungarian solve, and its optimal dual (u <= 0 on columns, v on labels) turns into a
dual of the hybrid LP with u'_i = u_i + sum of u over i's subsegment columns. When R's
solution is itself a hybrid solution (each prediction's subsegments take all of a
candidate set or nothing, and such a prediction has no one-to-one label) it is optimal;
otherwise every variable whose reduced cost under (u', v) exceeds UB - opt(R) is fixed
to 0. What is left is solved exactly by enumerate_subsets (combinations of the kept
subsets, each completed by the Hungarian algorithm) or, when that would take too many
completions, by CP-SAT hinted with the best known solution.
"""

from __future__ import annotations

import enum
import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from ortools.sat.python import cp_model
from scipy.optimize import linear_sum_assignment

from mapping.train.assign.problem import AssignmentProblem


class SolveStatus(str, enum.Enum):
    EMPTY = "empty"  # no labels
    HUNGARIAN = "hungarian"  # one-to-one only (no candidate subset, or plain mode): Hungarian optimum
    RELAXATION = "relaxation"  # a hybrid solution matches the relaxation's bound, hence optimal
    ENUMERATED = "enumerated"  # every combination of the subsets the bound leaves was completed: optimal
    OPTIMAL = "optimal"  # CP-SAT proved optimality
    FEASIBLE = "feasible"  # CP-SAT stopped at a limit with a solution at least as good as the hint
    FALLBACK = "fallback"  # CP-SAT returned no solution: the best known one (the hint)
    TIME_LIMIT = "time_limit"  # the assignment's wall-clock limit passed first: the best solution known then


# Integer costs: |round(cost x scale)| <= MAX_SCALED_COST. With at most MAX_LABELS labels the
# unassigned penalty stays below 2^43 and every total, bound and dual below 2^53: exact in the
# float64 of scipy's Hungarian and of the batched solver, and far inside CP-SAT's int64 range.
MAX_SCALED_COST = 2.0**31
MAX_LABELS = 1024


def integer_scale(max_abs_cost: float, cost_scale: float) -> float:
    """cost_scale, or (when costs that large would pass MAX_SCALED_COST) the largest power of two that keeps
    every |scaled cost| <= MAX_SCALED_COST. Exact (frexp / ldexp), so the host and the device agree."""
    if not math.isfinite(max_abs_cost):
        raise ValueError(f"assignment costs must be finite, got max |cost| {max_abs_cost}")
    if max_abs_cost * cost_scale <= MAX_SCALED_COST:
        return cost_scale
    _, exp = math.frexp(MAX_SCALED_COST / max_abs_cost)  # value = m 2^exp, 0.5 <= m < 1
    return math.ldexp(1.0, exp - 1)


def scaled(cost: np.ndarray, scale: float) -> np.ndarray:
    return np.rint(cost * scale).astype(np.int64)


Clock = Callable[[], float]  # monotonic seconds (time.monotonic; tests pass their own)


@dataclass(frozen=True)
class Deadline:
    """A wall-clock limit: `at` on `clock`'s scale (inf: none)."""

    at: float = math.inf
    clock: Clock = time.monotonic

    @staticmethod
    def after(seconds: float, clock: Clock = time.monotonic) -> "Deadline":
        return Deadline(clock() + seconds, clock)

    def left(self) -> float:
        return self.at - self.clock() if math.isfinite(self.at) else math.inf

    def passed(self) -> bool:
        return self.left() <= 0.0


@dataclass(frozen=True)
class Candidates:
    pred: np.ndarray  # (N,) int64 prediction of each candidate subset
    labels: tuple[tuple[int, ...], ...]  # (N,) labels ordered by subsegment (the local matching)
    cost: np.ndarray  # (N,) int64 cost of the local matching

    @staticmethod
    def none() -> "Candidates":
        return Candidates(np.zeros(0, np.int64), (), np.zeros(0, np.int64))


@dataclass(frozen=True)
class Solution:
    col: np.ndarray  # (G,) int64 column of each label; -1 when a chosen subset covers it
    chosen: tuple[int, ...]  # indices of the chosen candidates


def subsegment_starts(problem: AssignmentProblem) -> tuple[np.ndarray, np.ndarray]:
    counts = problem.subsegment_counts()
    return counts, np.cumsum(counts) - counts


def candidate_subsets(
    problem: AssignmentProblem, sub_cost: np.ndarray, max_size: int, per_subsegment: int, radius: float
) -> Candidates:
    """Bounded one-to-many candidates with their optimal local matching (see assign's docstring).

    Ordered by prediction, class, then label set (lexicographic); vectorised over the
    predictions with the same number of subsegments.
    """
    counts, starts = subsegment_starts(problem)
    found = [_size_candidates(problem, sub_cost, np.flatnonzero(counts == k), starts, k, per_subsegment, radius)
             for k in range(2, max_size + 1)]  # fmt: skip
    found = [f for f in found if f is not None]
    if not found:
        return Candidates.none()
    pred, cost = np.concatenate([f[0] for f in found]), np.concatenate([f[2] for f in found])
    labels = [tuple(int(j) for j in row) for f in found for row in f[1]]
    order = np.argsort(pred, kind="stable")  # each size group is in (prediction, class, set) order already
    return Candidates(pred[order].astype(np.int64), tuple(labels[n] for n in order), cost[order].astype(np.int64))


def _size_candidates(problem, sub_cost, preds, starts, k, per_subsegment, radius):
    """(pred (N,), labels by subsegment (N, k), cost (N,)) of the predictions `preds` with k subsegments, or None."""
    classes = problem.label_classes
    if len(preds) == 0 or len(classes) < k:
        return None
    rows = starts[preds][:, None] + np.arange(k)  # (n, k) subsegment rows
    kinds = np.unique(classes)
    same = classes[None, :] == kinds[:, None]  # (C, G)
    dist = np.where(same[None, None], problem.sub_distance[rows][:, :, None, :], np.inf)  # (n, k, C, G)
    width = min(per_subsegment or len(classes), len(classes))
    near = np.argsort(dist, axis=3, kind="stable")[..., :width]  # each subsegment's nearest labels of each class
    ok = np.take_along_axis(same[None, None], near, 3) & (np.take_along_axis(dist, near, 3) <= radius)
    # every way of taking one listed label per subsegment, chunked so that n x C x width^k stays bounded
    picks = np.array(list(itertools.product(range(width), repeat=k)))  # (T, k)
    perms = np.array(list(itertools.permutations(range(k))))  # perms[p, s]: set position matched to subsegment s
    step = max(1, 4_000_000 // (len(picks) * k * len(kinds)))
    out = []
    for lo in range(0, len(preds), step):
        sl = slice(lo, lo + step)
        lab = near[sl][:, np.arange(k), :, picks]  # (T, k, n, C)... reordered below
        valid = ok[sl][:, np.arange(k), :, picks]
        lab, valid = lab.transpose(2, 3, 0, 1), valid.transpose(2, 3, 0, 1).all(-1)  # (n, C, T, k), (n, C, T)
        lab = np.sort(lab, axis=-1)
        valid &= np.all(lab[..., 1:] != lab[..., :-1], axis=-1)  # k distinct labels
        who, cls, t = np.nonzero(valid)
        if len(who):
            out.append(np.unique(np.concatenate([(who + lo)[:, None], cls[:, None], lab[who, cls, t]], 1), axis=0))
    if not out:
        return None
    uniq = np.concatenate(out)  # rows (prediction, class, sorted set), lexicographic
    r, js = rows[uniq[:, 0]], uniq[:, 2:]
    total = sub_cost[r[:, None, :], js[:, perms]].sum(-1)  # (N, k!) local matching cost of each permutation
    best = total.argmin(1)
    ordered = js[np.arange(len(js))[:, None], perms[best]]  # label of subsegment s
    keep = np.all(problem.sub_distance[r, ordered] <= radius, axis=1)
    return preds[uniq[keep, 0]], ordered[keep], total[keep, best[keep]]


def unassigned_penalty(o2o: np.ndarray, cands: Candidates, num_labels: int) -> int:
    """Cost of leaving a label unassigned: above any difference in total matching cost."""
    values = [o2o.ravel().astype(np.float64)]
    if len(cands.cost):
        values.append(cands.cost / np.array([len(j) for j in cands.labels]))
    v = np.concatenate(values)
    lo, hi = float(v.min()), float(v.max())
    return int(math.ceil(num_labels * (hi - lo) + abs(lo) + abs(hi))) + 1


def label_table(o2o: np.ndarray, big: int) -> np.ndarray:
    """(G, Q + G) int64: label x [predictions | dummies]."""
    q, g = o2o.shape
    table = np.full((g, q + g), big, dtype=np.int64)
    table[:, :q] = o2o.T
    return table


def hungarian(table: np.ndarray) -> np.ndarray:
    """(G,) column of each label in the optimal assignment (every label gets one; columns >= G)."""
    rows, cols = linear_sum_assignment(table)
    assert np.array_equal(rows, np.arange(table.shape[0]))
    return cols.astype(np.int64)


def duals(table: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Optimal dual (u on columns, <= 0; v on labels) of the optimal assignment `col`.

    Complementary slackness: v_j = table[j, col_j] - u_{col_j}, u = 0 on free columns;
    -u of a matched column is its shortest alternating path to a free column, edge
    weights table[j, i] - table[j, col_j] (no negative cycle since `col` is optimal).
    """
    g, n = table.shape
    own = table[np.arange(g), col]
    w = table - own[:, None]
    free = np.ones(n, dtype=bool)
    free[col] = False
    base = w[:, free].min(1)
    edge = w[:, col]  # edge[j, j'] from col_j to col_j'
    dist = base.copy()
    for _ in range(g):
        new = np.minimum(base, (edge + dist[None, :]).min(1))
        if np.array_equal(new, dist):
            break
        dist = new
    u = np.zeros(n, dtype=np.int64)
    u[col] = -dist
    v = own + dist
    assert (table - u[None, :] - v[:, None]).min() >= 0, "dual infeasible: assignment not optimal"
    return u, v


@dataclass(frozen=True)
class Relaxation:
    bound: int  # opt(R) <= opt(hybrid)
    u: np.ndarray  # (Q + G,) hybrid dual on [predictions | dummies], <= 0
    v: np.ndarray  # (G,) hybrid dual on labels
    complete: tuple[int, ...]  # candidates whose every subsegment took its label in R
    solution: Solution | None  # R's optimum when it is a hybrid solution (then optimal)


def relaxation_bound(problem: AssignmentProblem, table: np.ndarray, sub_cost: np.ndarray, cands: Candidates, big: int):
    """Solve the assignment relaxation R (module docstring) and read it in hybrid terms."""
    q, g = problem.num_predictions, problem.num_labels
    counts, starts = subsegment_starts(problem)
    rows = np.unique(np.concatenate([starts[i] + np.arange(counts[i]) for i in np.unique(cands.pred)]))
    pos = {int(r): k for k, r in enumerate(rows)}
    allowed = np.zeros((len(rows), g), dtype=bool)
    for i, js in zip(cands.pred, cands.labels):
        for s, j in enumerate(js):
            allowed[pos[int(starts[i] + s)], j] = True
    s_r = len(rows)
    table_r = np.concatenate([table[:, :q], np.where(allowed, sub_cost[rows], big).T, table[:, q:]], axis=1)
    col_r = hungarian(table_r)
    u_r, v = duals(table_r, col_r)
    owner = problem.sub_owner[rows]
    u_sub = np.bincount(owner, weights=u_r[q : q + s_r], minlength=q).astype(np.int64)  # exact: |u| < 2^53
    u = np.concatenate([u_r[:q] + u_sub, u_r[q + s_r :]])
    # which labels did each prediction's subsegments take?
    col = np.where(col_r < q, col_r, np.where(col_r >= q + s_r, col_r - s_r, -1))
    taken: dict[int, dict[int, int]] = {}
    for j in np.flatnonzero(col < 0):
        r = int(rows[col_r[j] - q])
        i = int(problem.sub_owner[r])
        taken.setdefault(i, {})[r - int(starts[i])] = int(j)
    # a set's local matching in R costs the same as the candidate's (R may permute within ties)
    lookup = {(int(i), frozenset(js)): n for n, (i, js) in enumerate(zip(cands.pred, cands.labels))}
    complete, feasible = [], True
    for i, by_sub in sorted(taken.items()):
        n = lookup.get((i, frozenset(by_sub.values()))) if len(by_sub) == counts[i] else None
        if n is not None:
            complete.append(n)
        if n is None or np.any(col == i):
            feasible = False
    solution = Solution(col, tuple(complete)) if feasible else None
    return Relaxation(int(table_r[np.arange(g), col_r].sum()), u, v, tuple(complete), solution)


def _complete(table: np.ndarray, cands: Candidates, chosen: list[int]) -> tuple[Solution, int]:
    """The best hybrid solution that uses exactly the chosen (disjoint) subsets: Hungarian for the rest."""
    g, n_cols = table.shape
    free_label, free_col = np.ones(g, dtype=bool), np.ones(n_cols, dtype=bool)
    for n in chosen:
        free_label[list(cands.labels[n])] = False
        free_col[cands.pred[n]] = False
    rest, cols = np.flatnonzero(free_label), np.flatnonzero(free_col)
    col = np.full(g, -1, dtype=np.int64)
    cost = int(cands.cost[chosen].sum()) if chosen else 0
    if len(rest):
        sub = table[rest[:, None], cols[None, :]]
        picked = hungarian(sub)
        col[rest] = cols[picked]
        cost += int(sub[np.arange(len(rest)), picked].sum())
    return Solution(col, tuple(sorted(chosen))), cost


def reduced_subset_costs(cands: Candidates, relax: Relaxation) -> np.ndarray:
    """(N,) int64 reduced cost of every candidate subset under the relaxation's hybrid dual (>= 0)."""
    v_sum = np.array([relax.v[list(js)].sum() for js in cands.labels], dtype=np.int64)
    return cands.cost - relax.u[cands.pred] - v_sum


def upper_bound(
    table: np.ndarray, cands: Candidates, relax: Relaxation, hungarian_col: np.ndarray, deadline: Deadline = Deadline()
):
    """A good hybrid solution (the CP-SAT hint; its cost bounds the optimum from above).

    Start from the subsets the relaxation took completely, then add candidates greedily in
    order of reduced cost while that lowers the total (one Hungarian solve per try), until
    the deadline passes.
    """
    g = table.shape[0]
    best, best_cost = Solution(hungarian_col, ()), int(table[np.arange(g), hungarian_col].sum())
    chosen: list[int] = []
    if relax.complete:
        sol, cost = _complete(table, cands, list(relax.complete))
        if cost < best_cost:
            best, best_cost, chosen = sol, cost, list(relax.complete)
    reduced = reduced_subset_costs(cands, relax)
    for n in np.argsort(reduced, kind="stable"):
        n = int(n)
        if deadline.passed():
            break
        used = {j for m in chosen for j in cands.labels[m]}
        if n in chosen or used & set(cands.labels[n]) or any(cands.pred[m] == cands.pred[n] for m in chosen):
            continue
        sol, cost = _complete(table, cands, chosen + [n])
        if cost < best_cost:
            best, best_cost, chosen = sol, cost, chosen + [n]
    return best, best_cost


def enumerate_subsets(
    table: np.ndarray,
    cands: Candidates,
    reduced_y: np.ndarray,
    bound: int,
    hint: Solution,
    upper: int,
    limit: int,
    deadline: Deadline = Deadline(),
) -> tuple[Solution | None, bool]:
    """(the optimum by exhaustive search over the candidate subsets, True), (None, False) past `limit`
    completions, or (the best solution found, False) when the deadline passes first.

    A hybrid solution costs at least bound + the reduced costs of its subsets (the
    relaxation's dual is feasible for the hybrid LP and its objective is `bound`), so
    depth-first over disjoint combinations (one subset per prediction, cheapest reduced
    cost first) prunes every branch whose bound reaches the best cost found; each
    combination left is completed optimally by the Hungarian algorithm on the rest
    (_complete). Exact: the result costs the optimum of the program. Starts from the
    hint (cost `upper`), which covers the empty combination.
    """
    order = [int(n) for n in np.argsort(reduced_y, kind="stable") if bound + reduced_y[n] < upper]
    best, best_cost, done = hint, upper, 0
    stack: list[tuple[int, tuple[int, ...], int]] = [(0, (), 0)]  # (next position in order, chosen, their reduced cost)
    while stack:
        pos, chosen, red = stack.pop()
        if chosen and bound + red >= best_cost:  # the best cost fell since this node was pushed
            continue
        if chosen:
            done += 1
            if done > limit:
                return None, False
            if deadline.passed():
                return best, False
            sol, cost = _complete(table, cands, list(chosen))
            if cost < best_cost:
                best, best_cost = sol, cost
        used = {j for n in chosen for j in cands.labels[n]}
        preds = {int(cands.pred[n]) for n in chosen}
        # push in reverse so the cheapest extension is explored first
        for at in range(len(order) - 1, pos - 1, -1):
            n = order[at]
            if bound + red + reduced_y[n] >= best_cost or int(cands.pred[n]) in preds:
                continue
            if used.intersection(cands.labels[n]):
                continue
            stack.append((at + 1, chosen + (n,), red + int(reduced_y[n])))
    return best, True


def solve_cpsat(
    problem, table, cands, keep_x, keep_y, hint: Solution, capped: bool, det_limit: float, deadline: Deadline
):
    """CP-SAT over the kept variables -> (Solution, status); the hint with TIME_LIMIT once the deadline passed
    (the model's construction counts: CP-SAT gets the time left after it)."""
    g = table.shape[0]
    q = problem.num_predictions
    splittable = problem.subsegment_counts() >= 2
    model = cp_model.CpModel()
    # Dummy columns are interchangeable and never scarce (G of them for G labels): one
    # "unassigned" slack per label replaces them, without their symmetry.
    xs = {(int(j), int(i)): model.new_bool_var("") for j, i in zip(*np.nonzero(keep_x[:, :q]))}
    zs = {int(j): model.new_bool_var("") for j in np.flatnonzero(keep_x[:, q:].any(1))}
    ys = {int(n): model.new_bool_var("") for n in np.flatnonzero(keep_y)}
    cover: list[list] = [[] for _ in range(g)]
    per_col: dict[int, list] = {}
    for (j, i), var in xs.items():
        cover[j].append(var)
        per_col.setdefault(i, []).append(var)
    for j, var in zs.items():
        cover[j].append(var)
    subset_of: dict[int, list] = {}
    for n, var in ys.items():
        for j in cands.labels[n]:
            cover[j].append(var)
        subset_of.setdefault(int(cands.pred[n]), []).append(var)
    for j in range(g):
        assert cover[j], f"label {j} lost every variable"
        model.add_exactly_one(cover[j])
    for i in sorted(set(per_col) | set(subset_of)):
        if not capped and splittable[i]:
            group = subset_of.get(i, [])  # the reference: at most one subset, any number of o2o
        else:
            group = per_col.get(i, []) + subset_of.get(i, [])
        if len(group) > 1:
            model.add_at_most_one(group)
    big = int(table[0, q])
    model.minimize(
        sum(int(table[j, i]) * var for (j, i), var in xs.items())
        + sum(big * var for var in zs.values())
        + sum(int(cands.cost[n]) * var for n, var in ys.items())
    )
    for (j, i), var in xs.items():
        model.add_hint(var, int(hint.col[j] == i))
    for j, var in zs.items():
        model.add_hint(var, int(hint.col[j] >= q))
    for n, var in ys.items():
        model.add_hint(var, int(n in hint.chosen))
    solver = cp_model.CpSolver()
    solver.parameters.num_workers = 1  # parallelism is across samples; one worker is deterministic
    solver.parameters.random_seed = 0
    # the models left after the bound are tiny: symmetry detection and probing cost more than they save
    solver.parameters.symmetry_level = 0
    solver.parameters.cp_model_probing_level = 0
    solver.parameters.max_deterministic_time = det_limit
    left = deadline.left()
    if left <= 0.0:
        return hint, SolveStatus.TIME_LIMIT
    solver.parameters.max_time_in_seconds = min(left, 1e9)
    code = solver.solve(model)
    if code not in (cp_model.OPTIMAL, cp_model.FEASIBLE):
        return hint, SolveStatus.FALLBACK
    col = np.full(g, -1, dtype=np.int64)
    for (j, i), var in xs.items():
        if solver.boolean_value(var):
            col[j] = i
    unassigned = [j for j, var in zs.items() if solver.boolean_value(var)]
    col[unassigned] = q + np.arange(len(unassigned))  # distinct dummy columns
    chosen = tuple(sorted(n for n, var in ys.items() if solver.boolean_value(var)))
    return Solution(col, chosen), SolveStatus.OPTIMAL if code == cp_model.OPTIMAL else SolveStatus.FEASIBLE
