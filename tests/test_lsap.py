"""The batched LSAP kernel returns scipy's solutions (not just equal costs) and optimal duals."""

import numpy as np
import pytest
import torch

from engine.kernels.lsap import _solve_lsap, solve_lsap, tight_duals
from mapping.train.assign import program as lp


def _instances(rng, count, r, c, device):
    """Small integer costs (many ties), mixed orientations, random active rows / columns."""
    cost = torch.from_numpy(rng.integers(0, 5, size=(count, r, c)).astype(np.float64)).to(device)
    tr = torch.from_numpy(rng.random(count) < 0.5).to(device)
    n = max(r, c)
    row_on = np.zeros((count, n), bool)
    col_on = np.zeros((count, n), bool)
    for k in range(count):
        nr, nc = (c, r) if tr[k] else (r, c)
        cols = rng.random(nc) < 0.8
        col_on[k, :nc] = cols
        active = rng.choice(nr, size=min(int(rng.integers(0, nr + 1)), int(cols.sum())), replace=False)
        row_on[k, active] = True
    t = lambda a: torch.from_numpy(a).to(device)  # noqa: E731
    return cost, torch.arange(count, device=device), tr, t(row_on), t(col_on)


def test_solutions_equal_scipy_and_duals_are_optimal(device, rng):
    args = _instances(rng, 150, 6, 11, device)
    got, ref = solve_lsap(*args), _solve_lsap(*args)
    assert bool(got.feasible.all()) and bool(ref.feasible.all())
    assert torch.equal(got.total, ref.total)
    assert torch.equal(got.col4row, ref.col4row)  # scipy's tie-breaking, transcribed
    assert torch.equal(got.row4col, ref.row4col)
    cost, _, tr, row_on, col_on = args
    for u, v in ((got.u, got.v), tight_duals(*args, got)):
        for k in range(cost.shape[0]):
            c = (cost[k].T if tr[k] else cost[k]).cpu()
            rows = row_on[k, : c.shape[0]].nonzero()[:, 0].cpu()
            cols = col_on[k, : c.shape[1]].nonzero()[:, 0].cpu()
            if len(rows) == 0:
                continue
            red = c[rows][:, cols] - u[k, rows].cpu()[:, None] - v[k, cols].cpu()[None, :]
            assert red.min() >= 0  # dual feasible (integers: exact)
            assert float(u[k, rows].sum() + v[k, cols].sum()) == float(got.total[k])  # strong duality
            assert (v[k].cpu() <= 0).all()


def test_tight_duals_equal_the_programs_duals(device, rng):
    # the hybrid program's label tables: labels x [predictions | dummies]
    for _ in range(20):
        q, g = int(rng.integers(1, 8)), int(rng.integers(1, 8))
        o2o = rng.integers(-50, 100, size=(q, g))
        table = lp.label_table(o2o, lp.unassigned_penalty(o2o, lp.Candidates.none(), g))
        cost = torch.from_numpy(table.astype(np.float64))[None].to(device)
        one = torch.zeros(1, dtype=torch.long, device=device)
        row_on = torch.ones((1, q + g), dtype=torch.bool, device=device)
        row_on[:, g:] = False
        col_on = torch.ones((1, q + g), dtype=torch.bool, device=device)
        sol = solve_lsap(cost, one, one.bool(), row_on, col_on)
        u, v = tight_duals(cost, one, one.bool(), row_on, col_on, sol)
        col = sol.col4row[0, :g].long().cpu().numpy()
        assert np.array_equal(col, lp.hungarian(table))
        u_ref, v_ref = lp.duals(table, col)  # u on columns, v on labels
        assert np.array_equal(v[0].cpu().numpy(), u_ref) and np.array_equal(u[0, :g].cpu().numpy(), v_ref)


def test_infeasible_and_empty(device):
    cost = torch.zeros((1, 3, 2), dtype=torch.float64, device=device)
    one = torch.zeros(1, dtype=torch.long, device=device)
    on = torch.ones((1, 3), dtype=torch.bool, device=device)
    col_on = on.clone()
    col_on[0, 2] = False
    res = solve_lsap(cost, one, one.bool(), on, col_on)  # 3 rows, 2 columns
    assert not bool(res.feasible[0])
    res = solve_lsap(cost, one, one.bool(), torch.zeros_like(on), col_on)  # nothing to assign
    assert bool(res.feasible[0]) and float(res.total[0]) == 0 and bool((res.col4row == -1).all())
    empty = solve_lsap(cost, one[:0], one[:0].bool(), on[:0], on[:0])
    assert empty.total.shape == (0,)
    with pytest.raises(TypeError, match="float64"):
        solve_lsap(cost.float(), one, one.bool(), on, on)
    with pytest.raises(ValueError, match="row_on"):
        solve_lsap(cost, one, one.bool(), on[:, :2], on)
