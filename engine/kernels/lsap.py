"""Batched rectangular linear sum assignment (minimum cost), exact, with optimal duals, in warp.

Instance k assigns its active rows to distinct active columns of one cost table at minimum
total cost. Tables are float64 (integers up to 2^53 are exact there, so integer programs
solve exactly); an instance reads table `table[k]`, transposed when `transposed[k]` (its
rows are then the table's columns), and uses only the rows and columns switched on in
`row_on[k]` / `col_on[k]` (the orientation of the instance). Active rows must not
outnumber active columns.

The algorithm is scipy's `linear_sum_assignment` (Crouse's shortest augmenting path
variant of Jonker-Volgenant, scipy/optimize/rectangular_lsap), transcribed statement by
statement: rows are augmented in increasing order, the column list of each search is
filled in decreasing order and ties prefer a free column. So an instance's solution is
the one scipy returns for the same matrix restricted to its active rows and columns
(compacted in order), not just one of equal cost; tests check this against scipy.

One thread solves one instance (the instances are small: tens of rows and columns); on the
CPU backend the launch runs them one after another. The duals (u on rows, v on columns)
are those the algorithm maintains: cost[r, c] - u[r] - v[c] >= 0 on every active pair,
= 0 on the assignment, v <= 0 and v = 0 on unassigned columns (the dual of the
rectangular problem in which every row is assigned once and a column at most once).

`solve_lsap` is the public function (checks, scratch buffers, launch on the tensors'
device and torch's current stream, no host synchronisation); `_solve_lsap` is the
reference that calls scipy per instance (tests).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

from engine.kernels.launch import exec_of

wp.set_module_options({"enable_backward": False})

FEASIBLE, INFEASIBLE = 1, 0


@wp.func
def _entry(cost: wp.array3d(dtype=wp.float64), t: int, tr: int, r: int, c: int):
    if tr != 0:
        return cost[t, c, r]
    return cost[t, r, c]


@wp.func
def _dims(cost: wp.array3d(dtype=wp.float64), tr: int):
    """(rows, columns) of an instance: the table's, or swapped when transposed."""
    if tr != 0:
        return cost.shape[2], cost.shape[1]
    return cost.shape[1], cost.shape[2]


@wp.kernel
def lsap_kernel(
    cost: wp.array3d(dtype=wp.float64),  # (T, R, C) tables
    table: wp.array(dtype=wp.int32),  # (I,) table of each instance
    transposed: wp.array(dtype=wp.int32),  # (I,) 1: instance rows are the table's columns
    row_on: wp.array2d(dtype=wp.uint8),  # (I, n) rows to assign (instance orientation)
    col_on: wp.array2d(dtype=wp.uint8),  # (I, n) columns that may be used
    u: wp.array2d(dtype=wp.float64),  # (I, n) row duals (out)
    v: wp.array2d(dtype=wp.float64),  # (I, n) column duals (out)
    spc: wp.array2d(dtype=wp.float64),  # (I, n) scratch: shortest path costs
    path: wp.array2d(dtype=wp.int32),  # (I, n) scratch
    remaining: wp.array2d(dtype=wp.int32),  # (I, n) scratch
    sr: wp.array2d(dtype=wp.uint8),  # (I, n) scratch: rows scanned
    sc: wp.array2d(dtype=wp.uint8),  # (I, n) scratch: columns scanned
    col4row: wp.array2d(dtype=wp.int32),  # (I, n) out: column of each row, -1 inactive
    row4col: wp.array2d(dtype=wp.int32),  # (I, n) out: row of each column, -1 free
    total: wp.array(dtype=wp.float64),  # (I,) out: cost of the assignment
    status: wp.array(dtype=wp.int32),  # (I,) out: FEASIBLE / INFEASIBLE
):
    k = wp.tid()
    t = table[k]
    tr = transposed[k]
    nr, nc = _dims(cost, tr)
    inf = wp.float64(wp.inf)
    for r in range(row_on.shape[1]):  # every slot, also those past this orientation's row / column count
        u[k, r] = wp.float64(0.0)
        v[k, r] = wp.float64(0.0)
        col4row[k, r] = -1
        row4col[k, r] = -1
    ok = int(FEASIBLE)
    for cur in range(nr):
        if row_on[k, cur] == wp.uint8(0):
            continue
        # shortest augmenting path from row `cur` (scipy's augmenting_path)
        min_val = wp.float64(0.0)
        nrem = int(0)
        for it in range(nc):
            c = nc - it - 1
            if col_on[k, c] != wp.uint8(0):
                remaining[k, nrem] = c
                nrem += 1
        for r in range(nr):
            sr[k, r] = wp.uint8(0)
        for c in range(nc):
            sc[k, c] = wp.uint8(0)
            spc[k, c] = inf
        sink = int(-1)
        i = cur
        while sink == -1:
            index = int(-1)
            lowest = inf
            sr[k, i] = wp.uint8(1)
            for it in range(nrem):
                j = remaining[k, it]
                red = min_val + _entry(cost, t, tr, i, j) - u[k, i] - v[k, j]
                if red < spc[k, j]:
                    path[k, j] = i
                    spc[k, j] = red
                s = spc[k, j]
                if s < lowest or (s == lowest and row4col[k, j] == -1):
                    lowest = s
                    index = it
            min_val = lowest
            if min_val == inf or index < 0:
                break
            j = remaining[k, index]
            if row4col[k, j] == -1:
                sink = j
            else:
                i = row4col[k, j]
            sc[k, j] = wp.uint8(1)
            nrem -= 1
            remaining[k, index] = remaining[k, nrem]
        if sink < 0:
            ok = int(INFEASIBLE)
            break
        # dual update, then augmentation along the path
        u[k, cur] = u[k, cur] + min_val
        for r in range(nr):
            if sr[k, r] != wp.uint8(0) and r != cur:
                u[k, r] = u[k, r] + min_val - spc[k, col4row[k, r]]
        for c in range(nc):
            if sc[k, c] != wp.uint8(0):
                v[k, c] = v[k, c] - (min_val - spc[k, c])
        j = sink
        done = int(0)
        while done == 0:
            r = path[k, j]
            row4col[k, j] = r
            prev = col4row[k, r]
            col4row[k, r] = j
            j = prev
            if r == cur:
                done = 1
    acc = wp.float64(0.0)
    if ok == FEASIBLE:
        for r in range(nr):
            if row_on[k, r] != wp.uint8(0):
                acc += _entry(cost, t, tr, r, col4row[k, r])
    total[k] = acc
    status[k] = ok


@wp.kernel
def lsap_duals_kernel(
    cost: wp.array3d(dtype=wp.float64),  # (T, R, C) tables
    table: wp.array(dtype=wp.int32),  # (I,)
    transposed: wp.array(dtype=wp.int32),  # (I,)
    row_on: wp.array2d(dtype=wp.uint8),  # (I, n)
    col_on: wp.array2d(dtype=wp.uint8),  # (I, n)
    col4row: wp.array2d(dtype=wp.int32),  # (I, n) an optimal assignment of the active rows
    row4col: wp.array2d(dtype=wp.int32),  # (I, n)
    u0: wp.array2d(dtype=wp.float64),  # (I, n) its algorithm duals: kept where no column is free
    v0: wp.array2d(dtype=wp.float64),  # (I, n)
    own: wp.array2d(dtype=wp.float64),  # (I, n) scratch
    base: wp.array2d(dtype=wp.float64),  # (I, n) scratch
    dist: wp.array2d(dtype=wp.float64),  # (I, n) scratch
    u: wp.array2d(dtype=wp.float64),  # (I, n) out: row duals
    v: wp.array2d(dtype=wp.float64),  # (I, n) out: column duals, <= 0
):
    k = wp.tid()
    t = table[k]
    tr = transposed[k]
    nr, nc = _dims(cost, tr)
    inf = wp.float64(wp.inf)
    free = int(0)
    for c in range(nc):
        if col_on[k, c] != wp.uint8(0) and row4col[k, c] == -1:
            free = 1
    for r in range(row_on.shape[1]):
        u[k, r] = u0[k, r]
        v[k, r] = v0[k, r]
    if free == 0:  # every column taken: no path to a free one, the algorithm's duals stay
        return
    for r in range(row_on.shape[1]):
        u[k, r] = wp.float64(0.0)
        v[k, r] = wp.float64(0.0)
    # dist[r]: shortest alternating path from row r's column to a free column, edge weights
    # cost[r, c] - cost[r, col4row[r]] (no negative cycle: the assignment is optimal)
    for r in range(nr):
        dist[k, r] = inf
        if row_on[k, r] != wp.uint8(0):
            own[k, r] = _entry(cost, t, tr, r, col4row[k, r])
            b = inf
            for c in range(nc):
                if col_on[k, c] != wp.uint8(0) and row4col[k, c] == -1:
                    b = wp.min(b, _entry(cost, t, tr, r, c) - own[k, r])
            base[k, r] = b
            dist[k, r] = b
    for it in range(nr):
        changed = int(0)
        for r in range(nr):
            if row_on[k, r] != wp.uint8(0):
                best = base[k, r]
                for r2 in range(nr):
                    if row_on[k, r2] != wp.uint8(0):
                        best = wp.min(best, _entry(cost, t, tr, r, col4row[k, r2]) - own[k, r] + dist[k, r2])
                if best < dist[k, r]:
                    dist[k, r] = best
                    changed = 1
        if changed == 0:
            break
    for r in range(nr):
        if row_on[k, r] != wp.uint8(0):
            v[k, col4row[k, r]] = -dist[k, r]
            u[k, r] = own[k, r] + dist[k, r]


@dataclass(frozen=True)
class LsapResult:
    """Solutions of I instances, in each instance's orientation (n = max(R, C) slots per row)."""

    col4row: torch.Tensor  # (I, n) int32 column of each active row; -1 for inactive rows
    row4col: torch.Tensor  # (I, n) int32 row of each column; -1 for unused (and inactive) columns
    u: torch.Tensor  # (I, n) float64 row duals (0 on inactive rows)
    v: torch.Tensor  # (I, n) float64 column duals, <= 0 (0 on unused and inactive columns)
    total: torch.Tensor  # (I,) float64 cost of the assignment (0 when infeasible)
    feasible: torch.Tensor  # (I,) bool


def _check(cost, table, transposed, row_on, col_on) -> tuple[int, int]:
    if not isinstance(cost, torch.Tensor) or cost.ndim != 3:
        raise ValueError(f"cost must be a (T, R, C) tensor, got {tuple(getattr(cost, 'shape', ()))}")
    if cost.dtype != torch.float64:
        raise TypeError(f"cost must be float64 (exact for integers up to 2^53), got {cost.dtype}")
    n = max(cost.shape[1], cost.shape[2])
    count = table.shape[0] if isinstance(table, torch.Tensor) and table.ndim == 1 else -1
    if count < 0:
        raise ValueError(f"table must be an (I,) integer tensor, got {tuple(getattr(table, 'shape', ()))}")
    for name, t, shape in (("transposed", transposed, (count,)), ("row_on", row_on, (count, n)),
                           ("col_on", col_on, (count, n))):  # fmt: skip
        if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(getattr(t, 'shape', ()))}")
        if t.device != cost.device:
            raise ValueError(f"{name} must be on cost's device {cost.device}, got {t.device}")
    if table.device != cost.device:
        raise ValueError(f"table must be on cost's device {cost.device}, got {table.device}")
    return count, n


def solve_lsap(
    cost: torch.Tensor, table: torch.Tensor, transposed: torch.Tensor, row_on: torch.Tensor, col_on: torch.Tensor
) -> LsapResult:
    """Solve every instance (module docstring) on cost's device, without host synchronisation.

    cost (T, R, C) float64; table (I,) int, transposed (I,) bool; row_on / col_on (I, max(R, C))
    bool in the instance's orientation (entries past its row / column count are ignored).
    An instance with more active rows than columns, or no finite assignment, is infeasible.
    """
    count, n = _check(cost, table, transposed, row_on, col_on)
    dev = cost.device

    def new(dtype, shape=(count, n)):
        return torch.empty(shape, dtype=dtype, device=dev)

    out = LsapResult(new(torch.int32), new(torch.int32), new(torch.float64), new(torch.float64),
                     new(torch.float64, (count,)), torch.empty(count, dtype=torch.bool, device=dev))  # fmt: skip
    if count == 0:
        return out
    status = new(torch.int32, (count,))
    scratch = [new(torch.float64), new(torch.int32), new(torch.int32), new(torch.uint8), new(torch.uint8)]
    args = [cost.contiguous(), table.to(torch.int32).contiguous(), transposed.to(torch.int32).contiguous(),
            row_on.to(torch.uint8).contiguous(), col_on.to(torch.uint8).contiguous(), out.u, out.v, *scratch,
            out.col4row, out.row4col, out.total, status]  # fmt: skip
    device, stream = exec_of(cost)  # torch's current stream
    wp.launch(lsap_kernel, dim=count, inputs=[wp.from_torch(a, return_ctype=True) for a in args], device=device,
              stream=stream)  # fmt: skip
    out.feasible.copy_(status == FEASIBLE)
    return out


def tight_duals(
    cost: torch.Tensor,
    table: torch.Tensor,
    transposed: torch.Tensor,
    row_on: torch.Tensor,
    col_on: torch.Tensor,
    solution: LsapResult,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(u rows, v columns) (I, n): of all optimal duals of the instances' solutions, the one whose column
    duals are largest: v[col4row[r]] = -(shortest alternating path from that column to a free column),
    0 on free columns, u[r] = cost[r, col4row[r]] - v[col4row[r]] (mapping.train.assign.program.duals).
    Reduced costs under it are as large as possible on the columns, which prunes best. An instance
    without a free column keeps the solution's own duals."""
    count, n = _check(cost, table, transposed, row_on, col_on)
    dev = cost.device
    out = [torch.empty((count, n), dtype=torch.float64, device=dev) for _ in range(5)]  # own, base, dist, u, v
    if count:
        args = [cost.contiguous(), table.to(torch.int32).contiguous(), transposed.to(torch.int32).contiguous(),
                row_on.to(torch.uint8).contiguous(), col_on.to(torch.uint8).contiguous(), solution.col4row,
                solution.row4col, solution.u, solution.v, *out]  # fmt: skip
        device, stream = exec_of(cost)  # torch's current stream
        wp.launch(lsap_duals_kernel, dim=count, inputs=[wp.from_torch(a, return_ctype=True) for a in args],
                  device=device, stream=stream)  # fmt: skip
    return out[3], out[4]


def _solve_lsap(
    cost: torch.Tensor, table: torch.Tensor, transposed: torch.Tensor, row_on: torch.Tensor, col_on: torch.Tensor
) -> LsapResult:
    """Reference of solve_lsap: scipy.optimize.linear_sum_assignment per instance (solutions and totals only;
    u and v are NaN, the algorithm's duals being scipy-internal)."""
    from scipy.optimize import linear_sum_assignment  # noqa: PLC0415

    count, n = _check(cost, table, transposed, row_on, col_on)
    c_all, tab = cost.cpu().numpy(), table.cpu().numpy()
    trs, rows_on, cols_on = transposed.cpu().numpy(), row_on.cpu().numpy(), col_on.cpu().numpy()
    col4row = np.full((count, n), -1, np.int32)
    row4col = np.full((count, n), -1, np.int32)
    total, feasible = np.zeros(count), np.ones(count, bool)
    for k in range(count):
        c = c_all[tab[k]].T if trs[k] else c_all[tab[k]]
        rows = np.flatnonzero(rows_on[k][: c.shape[0]])
        cols = np.flatnonzero(cols_on[k][: c.shape[1]])
        if len(rows) > len(cols):
            feasible[k] = False
            continue
        try:
            a, b = linear_sum_assignment(c[np.ix_(rows, cols)]) if len(rows) else (np.zeros(0, int),) * 2
        except ValueError:  # infeasible (only inf entries left for some row)
            feasible[k] = False
            continue
        col4row[k, rows[a]] = cols[b]
        row4col[k, cols[b]] = rows[a]
        total[k] = c[rows[a], cols[b]].sum()
    nan = torch.full((count, n), float("nan"), dtype=torch.float64)
    to = lambda x: torch.from_numpy(x).to(cost.device)  # noqa: E731
    return LsapResult(to(col4row), to(row4col), nan.to(cost.device), nan.to(cost.device), to(total), to(feasible))
