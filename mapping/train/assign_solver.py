"""The integer program behind mapping.train.assign: candidates, bounds, Hungarian, CP-SAT.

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
to 0 and CP-SAT solves what is left, hinted with the best known solution.
"""

from __future__ import annotations

import enum
import itertools
import math
from dataclasses import dataclass

import numpy as np
from ortools.sat.python import cp_model
from scipy.optimize import linear_sum_assignment

from mapping.train.costs import AssignmentProblem


class SolveStatus(str, enum.Enum):
    EMPTY = "empty"  # no labels
    HUNGARIAN = "hungarian"  # one-to-one only (no candidate subset, or plain mode): Hungarian optimum
    RELAXATION = "relaxation"  # a hybrid solution matches the relaxation's bound, hence optimal
    OPTIMAL = "optimal"  # CP-SAT proved optimality
    FEASIBLE = "feasible"  # CP-SAT stopped at a limit with a solution at least as good as the hint
    FALLBACK = "fallback"  # CP-SAT returned no solution: the best known one (the hint)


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
    """Bounded one-to-many candidates with their optimal local matching (see assign's docstring)."""
    counts, starts = subsegment_starts(problem)
    classes = problem.label_classes
    preds, labels, costs = [], [], []
    for i in np.flatnonzero((counts >= 2) & (counts <= max_size)):
        k = int(counts[i])
        rows = np.arange(starts[i], starts[i] + k)
        dist = problem.sub_distance[rows]
        perms = np.array(list(itertools.permutations(range(k))))  # perms[p, s]: position matched to subsegment s
        for c in np.unique(classes):
            of_class = np.flatnonzero(classes == c)
            if len(of_class) < k:
                continue
            lists = []
            for s in range(k):
                near = of_class[np.argsort(dist[s, of_class], kind="stable")]
                near = near[dist[s, near] <= radius]
                lists.append(near[:per_subsegment] if per_subsegment else near)
            sets = sorted({tuple(sorted(t)) for t in itertools.product(*lists) if len(set(t)) == k})
            if not sets:
                continue
            js = np.array(sets)  # (n, k)
            local = sub_cost[rows][:, js]  # (k, n, k): [subsegment, set, position]
            total = local[np.arange(k)[None, None, :], np.arange(len(js))[:, None, None], perms[None]].sum(-1)
            best = total.argmin(1)
            for n, p in enumerate(best):
                ordered = js[n, perms[p]]  # label of subsegment s
                if np.all(dist[np.arange(k), ordered] <= radius):
                    preds.append(int(i))
                    labels.append(tuple(int(j) for j in ordered))
                    costs.append(int(total[n, p]))
    return Candidates(np.array(preds, dtype=np.int64), tuple(labels), np.array(costs, dtype=np.int64))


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
    g = table.shape[0]
    used = {j for n in chosen for j in cands.labels[n]}
    preds = {int(cands.pred[n]) for n in chosen}
    rest = np.array([j for j in range(g) if j not in used], dtype=np.int64)
    cols = np.array([i for i in range(table.shape[1]) if i not in preds], dtype=np.int64)
    col = np.full(g, -1, dtype=np.int64)
    cost = int(cands.cost[chosen].sum()) if chosen else 0
    if len(rest):
        sub = table[np.ix_(rest, cols)]
        picked = hungarian(sub)
        col[rest] = cols[picked]
        cost += int(sub[np.arange(len(rest)), picked].sum())
    return Solution(col, tuple(sorted(chosen))), cost


def upper_bound(table: np.ndarray, cands: Candidates, relax: Relaxation, hungarian_col: np.ndarray):
    """A good hybrid solution (the CP-SAT hint; its cost bounds the optimum from above).

    Start from the subsets the relaxation took completely, then add candidates greedily in
    order of reduced cost while that lowers the total (one Hungarian solve per try).
    """
    g = table.shape[0]
    best, best_cost = Solution(hungarian_col, ()), int(table[np.arange(g), hungarian_col].sum())
    chosen: list[int] = []
    if relax.complete:
        sol, cost = _complete(table, cands, list(relax.complete))
        if cost < best_cost:
            best, best_cost, chosen = sol, cost, list(relax.complete)
    reduced = cands.cost - relax.u[cands.pred] - np.array([relax.v[list(js)].sum() for js in cands.labels])
    for n in np.argsort(reduced, kind="stable"):
        n = int(n)
        used = {j for m in chosen for j in cands.labels[m]}
        if n in chosen or used & set(cands.labels[n]) or any(cands.pred[m] == cands.pred[n] for m in chosen):
            continue
        sol, cost = _complete(table, cands, chosen + [n])
        if cost < best_cost:
            best, best_cost, chosen = sol, cost, chosen + [n]
    return best, best_cost


def solve_cpsat(
    problem, table, cands, keep_x, keep_y, hint: Solution, capped: bool, det_limit: float, wall_limit: float
):
    """CP-SAT over the kept variables -> (Solution, status)."""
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
    solver.parameters.max_time_in_seconds = wall_limit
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
