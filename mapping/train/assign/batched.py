"""The hybrid assignment of a whole ProblemBatch at once: tensor operations and batched LSAP solves.

The same program as mapping.train.assign.hybrid (the paper's capped hybrid program over the
bounded candidate subsets), solved exactly for every problem of a training step together,
on the problems' device and without host synchronisation:

1. Integer costs, round(cost x scale) with program.integer_scale per problem (float64 holds
   them exactly).
2. Candidate subsets for every prediction with k = 2..K subsegments, per class: each
   subsegment's `candidates_per_subsegment` nearest labels within the distance bound, every
   pick of one label per subsegment, deduplicated as sets by sorting their keys, each set's
   optimal local matching over the k! orders, kept when it pairs every label within the
   bound: the candidates of program.candidate_subsets, in the same order.
3. One table per problem, labels x [Q predictions | Q K subsegment slots | G dummies]: the
   Hungarian solve of its prediction and dummy columns and the assignment relaxation R
   (with the slots of predictions that have candidates) in one batched LSAP launch
   (engine.kernels.lsap: scipy's algorithm, so the solutions are scipy's).
4. R's duals give a hybrid dual; R's solution is optimal when it is a hybrid solution.
   Otherwise the subsets R took completely are completed by one more batched solve, the
   better of that and the Hungarian solution is the upper bound UB, and a combination S of
   subsets can beat UB only if bound + its reduced costs < UB. When at most `batched_subsets`
   candidates pass that test, every combination of them (2^m - 1, disjoint labels, one
   subset per prediction) is completed by one batched solve and the cheapest solution wins:
   exact, as in program.enumerate_subsets.
A problem whose candidates or surviving subsets do not fit the fixed sizes of these tensors
is flagged `needs_host`: the caller solves it with the host path (its exact search and
CP-SAT). Plain (one-to-one) assignment is step 3's Hungarian on the float costs, oriented as
scipy orients a rectangular matrix, so it equals matching._hungarian exactly.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cache

import torch

from engine.kernels.lsap import LsapResult, solve_lsap, tight_duals
from mapping.train.assign.config import AssignConfig
from mapping.train.assign.problem import ProblemBatch
from mapping.train.assign.program import MAX_LABELS, MAX_SCALED_COST, SolveStatus

STATUSES: tuple[SolveStatus, ...] = tuple(SolveStatus)  # status codes: index into this
_CODE = {s: k for k, s in enumerate(STATUSES)}
# Fixed sizes per subset size k: predictions with k subsegments per problem, distinct label sets per
# (prediction, class). A problem past them goes to the host path.
PREDICTIONS_PER_SIZE = {2: 24, 3: 12, 4: 8}
SETS_PER_CLASS = {2: 16, 3: 27, 4: 40}  # up to width 4 for k = 2 and 3 for k = 3: every pick
MAX_WIDTH = 4  # candidates_per_subsegment the batched path takes (width^k picks per prediction and class)


def unsupported(cfg: AssignConfig) -> str | None:
    """Why cfg's program is outside the batched solver (None: it is inside)."""
    if not cfg.mask_aware:
        return None
    if not cfg.cap_o2o_of_splittable:
        return "assign.cap_o2o_of_splittable=false (the reference's program has no relaxation bound)"
    if not cfg.use_relaxation_bound:
        return "assign.use_relaxation_bound=false"
    if not 1 <= cfg.candidates_per_subsegment <= MAX_WIDTH:
        return f"assign.candidates_per_subsegment={cfg.candidates_per_subsegment} (batched: 1..{MAX_WIDTH})"
    if cfg.max_subset_size > max(PREDICTIONS_PER_SIZE):
        return f"assign.max_subset_size={cfg.max_subset_size} (batched: <= {max(PREDICTIONS_PER_SIZE)})"
    if cfg.batched_subsets < 1:
        return "assign.batched_subsets=0"
    return None


@dataclass(frozen=True)
class BatchSolution:
    """The assignment of every problem of a ProblemBatch (tensors on its device)."""

    o2o: torch.Tensor  # (P, Q) int64 label matched one-to-one, -1 if none
    o2m: torch.Tensor  # (P, Q, K) int64 label of each subsegment of a one-to-many match, -1 if none
    unassigned: torch.Tensor  # (P, G) bool: labels no prediction takes
    objective: torch.Tensor  # (P,) float64 the program's integer objective (scaled costs + penalties)
    cost: torch.Tensor  # (P,) float64 matching cost in cost units, unassigned labels excluded
    status: torch.Tensor  # (P,) int64 index into STATUSES
    needs_host: torch.Tensor  # (P,) bool: not settled here (sizes past the fixed ones): solve on the host

    def statuses(self) -> list[SolveStatus]:
        return [STATUSES[int(c)] for c in self.status.cpu()]


def _scale(pb: ProblemBatch, valid: torch.Tensor, filled: torch.Tensor, cost_scale: float) -> torch.Tensor:
    """(P,) program.integer_scale of each problem, on the device (frexp / ldexp: bit-equal to the host)."""
    zero = torch.zeros((), dtype=torch.float64, device=valid.device)
    m_o2o = torch.where(valid[:, None, :], pb.o2o_cost.abs(), zero).flatten(1)
    m_sub = torch.where(filled[..., None] & valid[:, None, None, :], pb.sub_cost.abs(), zero).flatten(1)
    m = torch.cat([m_o2o, m_sub, zero.expand(m_o2o.shape[0], 1)], 1).amax(1)
    _, exp = torch.frexp(MAX_SCALED_COST / torch.where(m > 0, m, torch.ones_like(m)))
    capped = torch.ldexp(torch.ones_like(m), (exp - 1).to(torch.float64))
    return torch.where(m * cost_scale <= MAX_SCALED_COST, torch.full_like(m, cost_scale), capped)


@dataclass(frozen=True)
class _Candidates:
    pred: torch.Tensor  # (P, N) int64 prediction of each candidate slot
    size: torch.Tensor  # (P, N) int64 k
    labels: torch.Tensor  # (P, N, K) int64 label of subsegment s (local matching order), -1 past k
    sorted_labels: torch.Tensor  # (P, N, K) int64 the set, ascending, then G (sentinel)
    cost: torch.Tensor  # (P, N) float64 integer cost of the local matching
    valid: torch.Tensor  # (P, N) bool


@cache
def _picks(width: int, k: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    picks = torch.tensor(list(itertools.product(range(width), repeat=k)), dtype=torch.long, device=device)
    perms = torch.tensor(list(itertools.permutations(range(k))), dtype=torch.long, device=device)
    return picks, perms


def _size_candidates(pb, sub_int, k: int, width: int, radius: float, classes, overflow):
    """Candidates of the predictions with exactly k subsegments (program._size_candidates, batched)."""
    p, q, kk, g = pb.sub_cost.shape
    dev = sub_int.device
    cap = min(q, PREDICTIONS_PER_SIZE[k])
    is_k = pb.sub_count == k
    overflow |= is_k.sum(1) > cap
    pred = torch.sort((~is_k).to(torch.int8), dim=1, stable=True).indices[:, :cap]  # (P, cap) first preds with k
    sel = torch.gather(is_k, 1, pred)
    rows = torch.arange(p, device=dev)[:, None]
    dist = pb.sub_distance[rows, pred][:, :, :k]  # (P, cap, k, G)
    cost = sub_int[rows, pred][:, :, :k]  # (P, cap, k, G)
    c = pb.num_classes
    same = classes[:, None, :] == torch.arange(c, device=dev)[None, :, None]  # (P, C, G)
    dc = torch.where(same[:, None, None], dist[:, :, :, None, :], float("inf"))  # (P, cap, k, C, G)
    vals, near = torch.sort(dc, dim=-1, stable=True)
    near, vals = near[..., :width], vals[..., :width]
    ok = torch.gather(same[:, None, None].expand(-1, cap, k, -1, -1), -1, near) & (vals <= radius)
    picks, perms = _picks(width, k, dev)
    t = picks.shape[0]
    pos = torch.arange(k, device=dev)
    lab = near.permute(0, 1, 3, 2, 4)[..., pos, picks]  # (P, cap, C, T, k)
    good = ok.permute(0, 1, 3, 2, 4)[..., pos, picks].all(-1) & sel[:, :, None, None]
    srt = torch.sort(lab, dim=-1).values
    good &= (srt[..., 1:] != srt[..., :-1]).all(-1)
    # sets as integer keys, sorted: duplicates become neighbours, the first of each run is the candidate
    radix = (g + 1) ** torch.arange(k - 1, -1, -1, device=dev)
    never = torch.iinfo(torch.int64).max
    key = torch.where(good, (srt * radix).sum(-1), torch.full_like(good, never, dtype=torch.long))
    key, order = torch.sort(key, dim=-1, stable=True)
    first = torch.cat([torch.ones_like(key[..., :1], dtype=torch.bool), key[..., 1:] != key[..., :-1]], -1)
    first &= key != never
    u = min(t, SETS_PER_CLASS[k])
    overflow |= first.sum(-1).flatten(1).amax(1) > u
    keep = torch.sort((~first).to(torch.int8), dim=-1, stable=True).indices[..., :u]  # firsts, in key order
    sets = torch.gather(torch.gather(srt, 3, order[..., None].expand_as(srt)), 3, keep[..., None].expand(-1, -1, -1, -1, k))
    valid = torch.gather(first, 3, keep)  # (P, cap, C, U)
    # optimal local matching of each set: min over the k! orders (the first on ties, as numpy's argmin)
    js = sets[..., perms]  # (P, cap, C, U, k!, k): label of subsegment s under each order
    cost_g = cost[:, :, None, None, None].expand(-1, -1, c, u, perms.shape[0], -1, -1)
    total = torch.gather(cost_g, -1, js[..., None]).squeeze(-1).sum(-1)  # (P, cap, C, U, k!)
    best = total.argmin(-1)
    ordered = torch.gather(js, 4, best[..., None, None].expand(-1, -1, -1, -1, 1, k)).squeeze(4)
    d_g = dist[:, :, None, None].expand(-1, -1, c, u, -1, -1)
    valid &= (torch.gather(d_g, -1, ordered[..., None]).squeeze(-1) <= radius).all(-1)
    n = cap * c * u
    pad = kk - k
    as_n = lambda x: x.reshape(p, n, *x.shape[4:])  # noqa: E731
    labels = torch.nn.functional.pad(as_n(ordered), (0, pad), value=-1)
    sorted_labels = torch.nn.functional.pad(as_n(sets), (0, pad), value=g)
    pred_n = pred[:, :, None, None].expand(-1, -1, c, u).reshape(p, n)
    return (pred_n, torch.full_like(pred_n, k), labels, sorted_labels,
            as_n(torch.gather(total, 4, best[..., None]).squeeze(-1)), as_n(valid))  # fmt: skip


def _candidates(pb: ProblemBatch, sub_int: torch.Tensor, cfg: AssignConfig, classes, overflow) -> _Candidates:
    p, q, kk, g = pb.sub_cost.shape
    width = min(cfg.candidates_per_subsegment, g)
    parts = [_size_candidates(pb, sub_int, k, width, cfg.max_label_distance_m, classes, overflow)
             for k in range(2, min(cfg.max_subset_size, kk) + 1) if g >= k and width > 0]  # fmt: skip
    if not parts:
        z = torch.zeros((p, 0), dtype=torch.long, device=sub_int.device)
        zk = z[..., None].expand(p, 0, kk)
        return _Candidates(z, z, zk, zk, z.double(), z.bool())
    return _Candidates(*(torch.cat([part[f] for part in parts], 1) for f in range(6)))


def _instances(table, row_on, col_on, duals: bool = False):
    """solve_lsap over instances (table index, rows, columns) of the shared tables (labels x columns);
    duals: with lsap.tight_duals instead of the algorithm's own."""
    count = row_on.shape[0]
    n = max(table.shape[1], table.shape[2])
    pad = lambda m, size: torch.nn.functional.pad(m, (0, n - size))  # noqa: E731
    args = (table, torch.arange(count, device=table.device) % table.shape[0],
            torch.zeros(count, dtype=torch.bool, device=table.device), pad(row_on, table.shape[1]),
            pad(col_on, table.shape[2]))  # fmt: skip
    res = solve_lsap(*args)
    if duals:
        u, v = tight_duals(*args, res)
        res = LsapResult(res.col4row, res.row4col, u, v, res.total, res.feasible)
    return res


def _plain(pb: ProblemBatch) -> BatchSolution:
    """One-to-one Hungarian on the float costs, as scipy solves the (Q, G_p) matrix of each problem."""
    p, q, g = pb.o2o_cost.shape
    dev = pb.o2o_cost.device
    valid = pb.label_classes >= 0
    n_lab = valid.sum(1)
    tr = q > n_lab  # scipy transposes a matrix with more rows than columns
    n = max(q, g)
    pad = lambda m: torch.nn.functional.pad(m, (0, n - m.shape[1]))  # noqa: E731
    preds_on = torch.ones((p, q), dtype=torch.bool, device=dev)
    row_on = torch.where(tr[:, None], pad(valid), pad(preds_on))
    col_on = torch.where(tr[:, None], pad(preds_on), pad(valid))
    res = solve_lsap(pb.o2o_cost.contiguous(), torch.arange(p, device=dev), tr, row_on, col_on)
    c4r = res.col4row.long()
    # transposed: rows are labels (col4row: their prediction); else rows are predictions (col4row: their label)
    lab_of_pred = torch.where(tr[:, None], _invert(c4r, n, q), c4r[:, :q])
    o2o = torch.where(lab_of_pred[:, :q] >= 0, lab_of_pred[:, :q], -1)
    taken = torch.zeros((p, g + 1), dtype=torch.bool, device=dev).scatter_(1, torch.where(o2o >= 0, o2o, g), True)
    status = torch.where(n_lab == 0, _CODE[SolveStatus.EMPTY], _CODE[SolveStatus.HUNGARIAN])
    return BatchSolution(
        o2o=o2o, o2m=torch.full((p, q, pb.slots), -1, dtype=torch.long, device=dev),
        unassigned=valid & ~taken[:, :g], objective=res.total, cost=res.total, status=status,
        needs_host=torch.zeros(p, dtype=torch.bool, device=dev),
    )  # fmt: skip


def _invert(col4row: torch.Tensor, n: int, size: int) -> torch.Tensor:
    """(P, n) column of each row -> (P, size) row of each column (-1 none)."""
    p = col4row.shape[0]
    rows = torch.arange(col4row.shape[1], device=col4row.device).expand(p, -1)
    out = torch.full((p, n + 1), -1, dtype=torch.long, device=col4row.device)
    out.scatter_(1, torch.where(col4row >= 0, col4row, n), rows)
    return out[:, :size]


def solve_batch(pb: ProblemBatch, cfg: AssignConfig) -> BatchSolution:
    """The optimal assignment of every problem (module docstring); needs_host marks the ones left to the host."""
    reason = unsupported(cfg)
    if reason is not None:
        raise ValueError(f"the batched assignment does not cover {reason}: use the host path (hybrid.assign_batch)")
    if pb.label_classes.shape[1] > MAX_LABELS:
        raise ValueError(f"assignment: at most {MAX_LABELS} labels per sample, got {pb.label_classes.shape[1]}")
    if pb.label_classes.shape[1] == 0:
        return _empty(pb)
    if not cfg.mask_aware:
        return _plain(pb)
    return _Hybrid(pb, cfg).solve()


def _empty(pb: ProblemBatch) -> BatchSolution:
    """No problem has a label."""
    p, q, k, _ = pb.sub_cost.shape
    dev = pb.o2o_cost.device
    zero = torch.zeros(p, dtype=torch.float64, device=dev)
    return BatchSolution(
        torch.full((p, q), -1, dtype=torch.long, device=dev), torch.full((p, q, k), -1, dtype=torch.long, device=dev),
        torch.zeros((p, 0), dtype=torch.bool, device=dev), zero, zero.clone(),
        torch.full((p,), _CODE[SolveStatus.EMPTY], dtype=torch.long, device=dev), torch.zeros(p, dtype=torch.bool, device=dev),
    )  # fmt: skip


class _Hybrid:
    """Steps 1-4 of the module docstring over one ProblemBatch (tensors (P, ...))."""

    def __init__(self, pb: ProblemBatch, cfg: AssignConfig):
        self.pb, self.cfg = pb, cfg
        p, q, k, g = pb.sub_cost.shape
        self.p, self.q, self.k, self.g = p, q, k, g
        self.dev = pb.o2o_cost.device
        self.valid = pb.label_classes >= 0
        self.n_lab = self.valid.sum(1)
        self.filled = pb.filled()
        scale = _scale(pb, self.valid, self.filled, cfg.cost_scale)
        self.o2o = torch.round(pb.o2o_cost * scale[:, None, None])  # round half to even, as np.rint
        self.sub = torch.round(pb.sub_cost * scale[:, None, None, None])
        self.overflow = torch.zeros(p, dtype=torch.bool, device=self.dev)
        self.cands = _candidates(pb, self.sub, cfg, pb.label_classes, self.overflow)
        self.width = q + q * k + g  # table columns: predictions | slots | dummies

    # ------------------------------------------------------------------ tables and masks

    def _penalty(self) -> torch.Tensor:
        """(P,) program.unassigned_penalty: above any difference in total matching cost."""
        c = self.cands
        inf = float("inf")  # Python scalars: no host-to-device copies
        per = c.cost / c.size.clamp(min=1)
        lows = [torch.where(self.valid[:, None, :], self.o2o, inf).flatten(1), torch.where(c.valid, per, inf)]
        highs = [torch.where(self.valid[:, None, :], self.o2o, -inf).flatten(1), torch.where(c.valid, per, -inf)]
        edge = torch.full((self.p, 1), inf, dtype=torch.float64, device=self.dev)
        lo = torch.cat(lows + [edge], 1).amin(1)
        hi = torch.cat(highs + [-edge], 1).amax(1)
        big = torch.ceil(self.n_lab * (hi - lo) + lo.abs() + hi.abs()) + 1
        return torch.where(self.n_lab > 0, big, torch.ones_like(big))

    def _table(self, big: torch.Tensor) -> torch.Tensor:
        """(P, G, W) labels x [predictions | slots | dummies]: a slot takes a label its candidates pair it with
        at the subsegment cost, any other at the penalty (as program.relaxation_bound)."""
        p, q, k, g = self.p, self.q, self.k, self.g
        c = self.cands
        allowed = torch.zeros(p * q * k * g + 1, dtype=torch.bool, device=self.dev)
        s = torch.arange(k, device=self.dev)
        flat = ((torch.arange(p, device=self.dev)[:, None, None] * q + c.pred[..., None]) * k + s) * g + c.labels
        on = c.valid[..., None] & (c.labels >= 0)
        allowed[torch.where(on, flat, p * q * k * g).reshape(-1)] = True
        allowed = allowed[:-1].view(p, q, k, g)
        slot_cost = torch.where(allowed, self.sub, big[:, None, None, None].expand(p, q, k, g))
        table = torch.cat([self.o2o.transpose(1, 2), slot_cost.permute(0, 3, 1, 2).reshape(p, g, q * k),
                           big[:, None, None].expand(p, g, g)], 2)  # fmt: skip
        return table.contiguous()

    def _cols(self, preds: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """(I, W) column mask of instances ordered (x, p): predictions (I, Q), slots (I, Q K), the dummies of
        the problem's labels (a problem has as many as labels, as program.label_table)."""
        return torch.cat([preds, slots, self.valid.repeat(preds.shape[0] // self.p, 1)], 1)

    # ------------------------------------------------------------------ solve

    def solve(self) -> BatchSolution:
        p, q, k, g = self.p, self.q, self.k, self.g
        c = self.cands
        n_cand = c.valid.shape[1]
        big = self._penalty()
        table = self._table(big)
        has = torch.zeros((p, q + 1), dtype=torch.bool, device=self.dev)
        has.scatter_(1, torch.where(c.valid, c.pred, q), True)
        slot_on = has[:, :q, None] & (torch.arange(k, device=self.dev) < self.pb.sub_count[..., None])
        all_preds = torch.ones((p, q), dtype=torch.bool, device=self.dev)
        no_slots = torch.zeros((p, q * k), dtype=torch.bool, device=self.dev)
        # 3. the Hungarian solution (predictions and dummies) and the relaxation R (+ slots): one launch
        rows = self.valid.repeat(2, 1)
        cols = torch.cat([self._cols(all_preds, no_slots), self._cols(all_preds, slot_on.reshape(p, q * k))])
        first = _instances(table, rows, cols, duals=True)
        hung_c4r, relax_c4r = first.col4row[:p, :g].long(), first.col4row[p:, :g].long()
        hung_total, bound = first.total[:p], first.total[p:]
        # 4. R's dual read for the hybrid program: a prediction's column dual plus its slots'
        lab_dual = torch.nn.functional.pad(first.u[p:, :g], (0, 1))
        col_dual = first.v[p:, : self.width]
        u_pred = col_dual[:, :q] + col_dual[:, q : q + q * k].reshape(p, q, k).sum(-1)
        lab_idx = torch.where(c.labels >= 0, c.labels, g)
        lab_sum = torch.gather(lab_dual, 1, lab_idx.flatten(1)).view_as(c.labels).sum(-1)
        reduced = c.cost - torch.gather(u_pred, 1, c.pred) - lab_sum  # >= 0
        # which labels R's slots took; R's solution is a hybrid one when every prediction's slots took
        # all of one candidate set or nothing, and such a prediction has no one-to-one label in R
        r4c = first.row4col[p:].long()
        taken = r4c[:, q : q + q * k].reshape(p, q, k)
        taken_sorted = torch.sort(torch.where(taken >= 0, taken, g), dim=-1).values
        n_taken = (taken >= 0).sum(-1)
        complete = (c.valid & (torch.gather(taken_sorted, 1, c.pred[..., None].expand(-1, -1, k)) == c.sorted_labels).all(-1)
                    & (torch.gather(n_taken, 1, c.pred) == torch.gather(self.pb.sub_count, 1, c.pred)))  # fmt: skip
        has_complete = torch.zeros((p, q + 1), dtype=torch.bool, device=self.dev)
        has_complete.scatter_(1, torch.where(complete, c.pred, q), True)
        bad = (n_taken > 0) & (~has_complete[:, :q] | (r4c[:, :q] >= 0))
        relax_ok = ~bad.any(1)
        # the upper bound: the Hungarian solution, or R's complete subsets completed (one more launch)
        every = torch.arange(n_cand, device=self.dev).expand(p, -1)
        up = self._complete(table, every, complete[:, None, :], complete.any(1)[:, None])
        use_up = complete.any(1) & (up.objective[:, 0] < hung_total)
        ub = torch.where(use_up, up.objective[:, 0], hung_total)
        # every combination of the subsets that can still beat the bound (one more launch)
        kept = c.valid & (bound[:, None] + reduced < ub[:, None])
        m = min(self.cfg.batched_subsets, n_cand)
        order = torch.sort(torch.where(kept, reduced, torch.full_like(reduced, float("inf"))), dim=1, stable=True)
        members = order.indices[:, :m]
        member_ok = torch.gather(kept, 1, members)
        bits = _bits(m, self.dev)  # (X, m)
        combo_ok = ~(bits[None] & ~member_ok[:, None]).any(-1) & self._compatible(members, bits)
        red = torch.where(bits[None], torch.gather(reduced, 1, members)[:, None], 0.0).sum(-1)
        combo_ok &= bound[:, None] + red < ub[:, None]
        chosen = bits[None] & combo_ok[..., None]  # (P, X, m)
        if bits.shape[0] == 0:  # no candidate anywhere
            chosen = torch.zeros((p, 1, 0), dtype=torch.bool, device=self.dev)
            combo_ok = torch.zeros((p, 1), dtype=torch.bool, device=self.dev)
        combos = self._complete(table, members, chosen, combo_ok)
        totals = torch.where(combo_ok, combos.objective, torch.full_like(combos.objective, float("inf")))
        every_total = torch.cat([ub[:, None], totals], 1)
        best = every_total.argmin(1)  # the upper bound first on ties
        # a combination with a candidate outside the m cheapest costs >= bound + the (m+1)-th reduced cost:
        # when that does not beat the best found, the search was exhaustive after all
        if n_cand > m:
            beyond = bound + order.values[:, m]
            self.overflow |= (kept.sum(1) > m) & (beyond < every_total.amin(1))
        # the solution of each problem, by the case that settled it
        at = torch.arange(p, device=self.dev)
        no_cands = ~c.valid.any(1)
        use_relax = ~no_cands & relax_ok
        gap_closed = ~no_cands & ~relax_ok & (ub == bound)
        pick_combo = ~no_cands & ~relax_ok & ~gap_closed & (best > 0)
        combo = (best - 1).clamp(min=0)
        c4r = torch.where(use_up[:, None], up.col4row[:, 0], hung_c4r)
        sel = complete & use_up[:, None]
        in_slot = (relax_c4r >= q) & (relax_c4r < q + q * k)
        c4r = torch.where(use_relax[:, None], torch.where(in_slot, -1, relax_c4r), c4r)
        sel = torch.where(use_relax[:, None], complete, sel)
        best_members = torch.zeros((p, n_cand + 1), dtype=torch.bool, device=self.dev)
        best_members.scatter_(1, torch.where(chosen[at, combo], members, n_cand), True)
        c4r = torch.where(pick_combo[:, None], combos.col4row[at, combo], c4r)
        sel = torch.where(pick_combo[:, None], best_members[:, :n_cand], sel)
        status = torch.full((p,), _CODE[SolveStatus.ENUMERATED], dtype=torch.long, device=self.dev)
        status = torch.where(use_relax | gap_closed, _CODE[SolveStatus.RELAXATION], status)
        status = torch.where(no_cands, _CODE[SolveStatus.HUNGARIAN], status)
        status = torch.where(self.n_lab == 0, _CODE[SolveStatus.EMPTY], status)
        return self._solution(c4r, sel, big, status)

    def _compatible(self, members: torch.Tensor, bits: torch.Tensor) -> torch.Tensor:
        """(P, X) no two members of a combination share a label or a prediction."""
        c, g = self.cands, self.g
        m = members.shape[1]
        lab = torch.gather(c.labels, 1, members[..., None].expand(-1, -1, c.labels.shape[2]))  # (P, m, K)
        pred = torch.gather(c.pred, 1, members)
        lab = torch.where(lab >= 0, lab, g + torch.arange(m, device=lab.device)[None, :, None])  # no false sharing
        share = (lab[:, :, None, :, None] == lab[:, None, :, None, :]).any(-1).any(-1) | (pred[:, :, None] == pred[:, None])
        share &= ~torch.eye(m, dtype=torch.bool, device=lab.device)
        both = bits[:, :, None] & bits[:, None, :]  # (X, m, m)
        return ~(both[None] & share[:, None]).flatten(2).any(-1)

    def _complete(self, table: torch.Tensor, index: torch.Tensor, chosen: torch.Tensor, live: torch.Tensor):
        """Best solutions using exactly the chosen candidates (index (P, M), chosen (P, X, M) disjoint) and
        the Hungarian algorithm on the rest, as program._complete: one batched launch of P X instances, of
        which only the `live` (P, X) ones do any work."""
        p, x, n = chosen.shape
        c = self.cands
        g, q, k = self.g, self.q, self.k
        labels = torch.gather(c.labels, 1, index[..., None].expand(-1, -1, c.labels.shape[2]))  # (P, M, K)
        on = chosen[..., None] & (labels >= 0)[:, None]  # (P, X, M, K)
        covered = torch.zeros((p, x, g + 1), dtype=torch.bool, device=self.dev)
        covered.scatter_(2, torch.where(on, labels[:, None], g).reshape(p, x, -1), True)
        used = torch.zeros((p, x, q + 1), dtype=torch.bool, device=self.dev)
        used.scatter_(2, torch.where(chosen, torch.gather(c.pred, 1, index)[:, None], q), True)
        rows = (self.valid[:, None] & ~covered[..., :g] & live[..., None]).transpose(0, 1).reshape(x * p, g)
        preds = (~used[..., :q]).transpose(0, 1).reshape(x * p, q)
        cols = self._cols(preds, torch.zeros((x * p, q * k), dtype=torch.bool, device=self.dev))
        res = _instances(table, rows, cols)
        sub_cost = torch.where(chosen, torch.gather(c.cost, 1, index)[:, None], 0.0).sum(-1)
        total = res.total.view(x, p).T + sub_cost
        col4row = res.col4row.long().view(x, p, -1).transpose(0, 1)[..., :g]
        return _Completion(col4row, total)

    def _solution(self, c4r: torch.Tensor, chosen: torch.Tensor, big: torch.Tensor, status) -> BatchSolution:
        """o2o / o2m / objective / cost from each label's column (-1: covered by a chosen subset)."""
        p, q, k, g = self.p, self.q, self.k, self.g
        c = self.cands
        c4r = torch.where(self.valid, c4r, -1)
        is_pred = (c4r >= 0) & (c4r < q)
        lab = torch.arange(g, device=self.dev).expand(p, -1)
        o2o = torch.full((p, q + 1), -1, dtype=torch.long, device=self.dev)
        o2o.scatter_(1, torch.where(is_pred, c4r, q), torch.where(is_pred, lab, -1))
        o2m = torch.full((p, q + 1, k), -1, dtype=torch.long, device=self.dev)
        where = torch.where(chosen, c.pred, q)[..., None].expand(-1, -1, k)
        o2m.scatter_(1, where, torch.where(chosen[..., None], c.labels, -1))
        o2o, o2m = o2o[:, :q], o2m[:, :q]
        unassigned = c4r >= q + q * k
        col = torch.where(is_pred, c4r, 0)[..., None]
        pair = torch.gather(self.o2o.transpose(1, 2), 2, col).squeeze(-1)
        chosen_cost = torch.where(chosen, c.cost, 0.0).sum(1)
        objective = torch.where(is_pred, pair, 0.0).sum(1) + big * unassigned.sum(1) + chosen_cost
        # the matching cost in cost units (unscaled): one-to-one pairs and the chosen subsets' subsegments
        real = torch.gather(self.pb.o2o_cost.transpose(1, 2), 2, col).squeeze(-1)
        on = o2m >= 0
        sub_real = torch.gather(self.pb.sub_cost, 3, torch.where(on, o2m, 0)[..., None]).squeeze(-1)
        cost = torch.where(is_pred, real, 0.0).sum(1) + torch.where(on, sub_real, 0.0).flatten(1).sum(1)
        return BatchSolution(o2o, o2m, unassigned & self.valid, objective, cost, status, self.overflow.clone())


@dataclass(frozen=True)
class _Completion:
    col4row: torch.Tensor  # (P, X, G) column of each label, -1 where covered (or padding)
    objective: torch.Tensor  # (P, X) integer objective including the chosen subsets


@cache
def _bits(m: int, device: torch.device) -> torch.Tensor:
    """(2^m - 1, m) bool: every non-empty subset of m items."""
    codes = torch.arange(1, 2**m, device=device)
    return (codes[:, None] >> torch.arange(m, device=device)) & 1 == 1
