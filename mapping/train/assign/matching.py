"""Assignment of predictions to target elements for every decoder layer and sample of a batch.

Two assigners with one interface, `assigner(outputs, batch) -> Matchings`:
- HungarianAssigner: MapTR's one-to-one assignment on c_o2o (costs.problem_batch: focal
  class cost, permutation-invariant point L1 and, when its weight is > 0, the rendered
  Dice cost), scipy's algorithm in the batched LSAP kernel: on a GPU the step does not
  wait for the host.
- MaskAwareAssigner: the paper's hybrid one-to-one / one-to-many assignment: each
  prediction is split by its sample's BEV mask (mapping.geometry.split_by_mask on
  Batch.bev_mask; a prediction whose top class is ped_crossing is split as a ring), the
  costs built by costs.problem_batch and the programs solved either all at once by
  batched.solve_batch (assign.solver=batched; the few problems it leaves go to the host
  path in worker processes) or one after another by hybrid.assign_batch (solver=host).
Both evaluate the costs of every decoder layer and sample in one batched pass on the
predictions' device. Problem p is layer p // B, sample p % B.

Matchings (tensors on the predictions' device) is what the losses read; indexing it,
matchings[layer][sample], gives the host view (Matching: an AssignmentResult and the fully
masked flags) for tests and diagnostics.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from mapping.geometry import MaskSplit, polygon_class_ids, split_by_mask
from mapping.model.model import MapOutputs
from mapping.train.assign.batched import STATUSES, BatchSolution, solve_batch, unsupported
from mapping.train.assign.config import AssignConfig, CostConfig
from mapping.train.assign.costs import element_costs, problem_batch
from mapping.train.assign import masked_o2o
from mapping.train.assign.hybrid import AssignmentResult, SolveStatus, assign, assign_batch
from mapping.train.assign.problem import ProblemBatch
from mapping.train.assign.program import Deadline
from mapping.train.dataset import Batch

_CODE = {s: k for k, s in enumerate(STATUSES)}


@dataclass(frozen=True)
class Matching:
    """The assignment of one decoder layer and sample (host view)."""

    result: AssignmentResult
    fully_masked: np.ndarray  # (Q,) bool: no observed part (no subsegment); all False without a mask

    @property
    def o2o(self) -> np.ndarray:
        return self.result.o2o


@dataclass(frozen=True)
class Matchings:
    """The assignment of every decoder layer and sample of a batch, as tensors on one device.

    G is the batch's label padding (Batch.label_classes.shape[1]); labels are indices into it.
    """

    o2o: torch.Tensor  # (layers, B, Q) int64 label matched one-to-one, -1 if none
    o2m: torch.Tensor  # (layers, B, Q, K) int64 label of each subsegment of a one-to-many match, -1 if none
    assigned: torch.Tensor  # (layers, B, Q, G) bool every label of the prediction (the union the Dice loss renders)
    fully_masked: torch.Tensor  # (layers, B, Q) bool no observed part (no subsegment); all False without a mask
    unassigned: torch.Tensor  # (layers, B, G) bool labels no prediction takes
    cost: torch.Tensor  # (layers, B) float64 matching cost in cost units
    status: torch.Tensor  # (layers, B) int64 index into batched.STATUSES

    @property
    def num_layers(self) -> int:
        return int(self.o2o.shape[0])

    @property
    def first(self) -> torch.Tensor:
        """(layers, B, Q) the first label of each prediction's group (its one-to-one label, else its first
        one-to-many label), -1 for an unmatched prediction; the class it is trained to predict."""
        return torch.where(self.o2o >= 0, self.o2o, self.o2m[..., 0] if self.o2m.shape[-1] else self.o2o)

    def __len__(self) -> int:
        return self.num_layers

    def __getitem__(self, layer: int) -> tuple[Matching, ...]:
        """The host view of one decoder layer (copies to the host: for tests and diagnostics)."""
        o2o, o2m, assigned = self.o2o[layer].cpu().numpy(), self.o2m[layer].cpu().numpy(), self.assigned[layer].cpu().numpy()
        masked, unassigned = self.fully_masked[layer].cpu().numpy(), self.unassigned[layer].cpu().numpy()
        cost, status = self.cost[layer].cpu().numpy(), self.status[layer].cpu().numpy()
        out = []
        for b in range(o2o.shape[0]):
            groups = tuple(tuple(int(j) for j in row if j >= 0) for row in o2m[b])
            extra = tuple((int(i), int(j)) for i, j in zip(*np.nonzero(assigned[b]))
                          if j != o2o[b, i] and j not in groups[i])  # fmt: skip
            result = AssignmentResult(o2o[b].astype(np.int64), groups, extra, tuple(np.flatnonzero(unassigned[b]).tolist()),
                                      float(cost[b]), STATUSES[int(status[b])])  # fmt: skip
            out.append(Matching(result, masked[b]))
        return tuple(out)

    @staticmethod
    def from_results(matchings, num_labels: int, slots: int, device: torch.device | str) -> "Matchings":
        """[layer][sample] host Matchings (AssignmentResult + fully masked flags) as tensors."""
        layers, bsz = len(matchings), len(matchings[0]) if matchings else 0
        q = len(matchings[0][0].fully_masked) if bsz else 0
        o2o = np.full((layers, bsz, q), -1, np.int64)
        o2m = np.full((layers, bsz, q, slots), -1, np.int64)
        assigned = np.zeros((layers, bsz, q, num_labels), bool)
        masked = np.zeros((layers, bsz, q), bool)
        unassigned = np.zeros((layers, bsz, num_labels), bool)
        cost, status = np.zeros((layers, bsz)), np.zeros((layers, bsz), np.int64)
        for layer, row in enumerate(matchings):
            for b, m in enumerate(row):
                r = m.result
                o2o[layer, b], masked[layer, b] = r.o2o, m.fully_masked
                for i, group in enumerate(r.label_groups()):
                    assigned[layer, b, i, list(group)] = True
                for i, js in enumerate(r.o2m):
                    if len(js) > slots:
                        raise ValueError(f"a one-to-many match of {len(js)} labels needs {len(js)} slots, got {slots}")
                    o2m[layer, b, i, : len(js)] = js
                unassigned[layer, b, list(r.unassigned)] = True
                cost[layer, b], status[layer, b] = r.cost, _CODE[r.status]
        t = lambda a: torch.from_numpy(a).to(device)  # noqa: E731
        return Matchings(t(o2o), t(o2m), t(assigned), t(masked), t(unassigned), t(cost), t(status))


def unfold_single_pieces(m: Matchings, swapped: torch.Tensor) -> Matchings:
    """One-to-one matches on the pairs masked_o2o.fold swapped ((P, Q, G), P = layers x B problems, layer-major)
    become one-to-many matches of that one label (slot 0); the labels each prediction takes, the costs and the
    statuses are unchanged."""
    layers, bsz, q = m.o2o.shape
    if m.o2m.shape[-1] == 0 or swapped.shape[-1] == 0:
        return m
    sw = swapped.view(layers, bsz, q, -1)
    hit = (m.o2o >= 0) & torch.gather(sw, 3, m.o2o.clamp(min=0)[..., None])[..., 0]
    o2m = m.o2m.clone()
    o2m[..., 0] = torch.where(hit, m.o2o, o2m[..., 0])
    return dataclasses.replace(m, o2o=torch.where(hit, torch.full_like(m.o2o, -1), m.o2o), o2m=o2m)


class Assigner(Protocol):
    def __call__(self, outputs: MapOutputs, batch: Batch) -> Matchings: ...


def hungarian_match(
    logits: torch.Tensor,
    points: torch.Tensor,
    label_classes: torch.Tensor,
    label_points: torch.Tensor,
    cost: CostConfig,
) -> AssignmentResult:
    """Minimum-cost one-to-one matching of Q predictions (Q, C) / (Q, L, 2) to G labels (G,) / (G, L, 2).

    min(Q, G) pairs; with more labels than predictions the rest are reported unassigned. The
    per-problem reference of HungarianAssigner (element_costs, then scipy).
    """
    q, g = points.shape[0], label_classes.shape[0]
    if g == 0:
        return AssignmentResult(np.full(q, -1, np.int64), ((),) * q, (), (), 0.0, SolveStatus.EMPTY)
    with torch.no_grad():
        c = element_costs(logits.float(), points.float(), label_classes.long(), label_points.float(), cost)
    return _hungarian(c.double().cpu().numpy())


def _hungarian(c: np.ndarray) -> AssignmentResult:
    """Rectangular Hungarian on a (Q, G) host cost matrix."""
    q, g = c.shape
    if g == 0:
        return AssignmentResult(np.full(q, -1, np.int64), ((),) * q, (), (), 0.0, SolveStatus.EMPTY)
    if not np.isfinite(c).all():
        raise ValueError("matching cost has non-finite entries (NaN predictions?)")
    rows, cols = linear_sum_assignment(c)
    o2o = np.full(q, -1, np.int64)
    o2o[rows] = cols
    unassigned = tuple(sorted(set(range(g)) - set(cols.tolist())))
    return AssignmentResult(o2o, ((),) * q, (), unassigned, float(c[rows, cols].sum()), SolveStatus.HUNGARIAN)


def _problems(outputs: MapOutputs, batch: Batch):
    """Every (layer, sample) pair as one problem, layer-major (p = layer B + b): logits (P, Q, C),
    points (P, Q, L, 2), the sample of each problem (P,)."""
    layers, bsz, q, n = outputs.points.shape[:4]
    logits = outputs.cls_logits.detach().float().reshape(layers * bsz, q, -1)
    points = outputs.points.detach().float().reshape(layers * bsz, q, n, 2)
    sample = torch.arange(bsz, device=points.device).repeat(layers)
    return logits, points, sample


def split_predictions(points: torch.Tensor, logits: torch.Tensor, masks: torch.Tensor, mask_index: torch.Tensor):
    """Observed runs (a MaskSplit) of M predictions (M, L, 2) normalised, each under masks[mask_index[m]].

    masks (K, H, W) bool; a prediction whose top class is a polygon class is split as a
    ring. A prediction left with no run (fully masked, or only runs shorter than
    MIN_SUBSEGMENT_POINTS) has num_pieces 0.
    """
    closed = torch.isin(logits.argmax(-1), polygon_class_ids(logits.device))
    kw = dict(normalized=True, num_points=points.shape[1], mask_index=mask_index)
    return split_by_mask(points.detach().float(), closed, masks, **kw)


def _matchings(sol: BatchSolution, pb: ProblemBatch, layers: int, bsz: int, split: bool = True) -> Matchings:
    """A BatchSolution of layer-major problems as Matchings (no host synchronisation); split False: no mask,
    so nothing is fully masked."""
    p, q, k = sol.o2m.shape
    g = pb.label_classes.shape[1]
    assigned = torch.zeros((p, q, g + 1), dtype=torch.bool, device=sol.o2o.device)
    assigned.scatter_(2, torch.where(sol.o2o >= 0, sol.o2o, g)[..., None], True)
    assigned.scatter_(2, torch.where(sol.o2m >= 0, sol.o2m, g), True)
    view = lambda t: t.reshape(layers, bsz, *t.shape[1:])  # noqa: E731
    return Matchings(view(sol.o2o), view(sol.o2m), view(assigned[..., :g]), view((pb.sub_count == 0) & split),
                     view(sol.unassigned), view(sol.cost), view(sol.status))  # fmt: skip


def _host_results(problems, cfg: AssignConfig, executor: Executor | None, deadline: Deadline):
    """assign() of every problem: on the executor's processes when given, else assign_batch here."""
    if isinstance(executor, ProcessPoolExecutor):
        return list(executor.map(assign, problems, [cfg] * len(problems), [deadline] * len(problems)))
    return assign_batch(problems, cfg, executor, deadline)


def _patch(sol: BatchSolution, index: list[int], results: list[AssignmentResult], slots: int, g: int) -> BatchSolution:
    """The solution with the host results of problems `index` in their rows."""
    n, q = len(index), sol.o2o.shape[1]
    o2o = np.stack([r.o2o for r in results])
    o2m = np.full((n, q, slots), -1, np.int64)
    unassigned = np.zeros((n, g), bool)
    for row, r in enumerate(results):
        for i, js in enumerate(r.o2m):
            o2m[row, i, : len(js)] = js
        unassigned[row, list(r.unassigned)] = True
    dev = sol.o2o.device
    at = torch.tensor(index, device=dev)
    put = lambda t, a: t.index_copy(0, at, torch.as_tensor(a, dtype=t.dtype).to(dev))  # noqa: E731
    cost = np.array([r.cost for r in results])
    status = np.array([_CODE[r.status] for r in results], np.int64)
    return BatchSolution(put(sol.o2o, o2o), put(sol.o2m, o2m), put(sol.unassigned, unassigned), sol.objective,
                         put(sol.cost, cost), put(sol.status, status), sol.needs_host)  # fmt: skip


class HungarianAssigner:
    """One-to-one Hungarian assignment per decoder layer and sample (the plain baseline).

    The costs of all layers and samples come from one batched pass (costs.problem_batch) and
    every problem is solved by one batched LSAP launch (solver batched, the default), or by
    scipy on the host one problem after another (solver host).
    """

    def __init__(self, cost: CostConfig, solver: str = "batched"):
        self.cost, self.solver = cost, solver

    def __call__(self, outputs: MapOutputs, batch: Batch) -> Matchings:
        logits, points, sample = _problems(outputs, batch)
        pb = problem_batch(logits, points, sample, batch.label_classes, batch.label_points, None, self.cost, 0)
        if self.solver == "host":
            g = batch.label_classes.shape[1]
            flat = [_hungarian(p.o2o_cost) for p in pb.to_problems()]
            q = points.shape[1]
            nested = [[Matching(flat[layer * batch.size + b], np.zeros(q, bool)) for b in range(batch.size)]
                      for layer in range(outputs.num_layers)]  # fmt: skip
            return Matchings.from_results(nested, g, 0, points.device)
        return _matchings(solve_batch(pb, AssignConfig(mask_aware=False, cost=self.cost)), pb, outputs.num_layers,
                          batch.size, split=False)  # fmt: skip


class MaskAwareAssigner:
    """The hybrid assignment (paper Sec. 3.2) per decoder layer and sample.

    One batched pass splits every layer's predictions by their sample's mask and builds all
    cost matrices on the predictions' device. solver batched: batched.solve_batch settles
    every problem it can at once; the step then reads one flag per problem (a host
    synchronisation) and hands the rest, if any, to the host path (exact search, CP-SAT) on
    `assign.workers` processes. solver host: hybrid.assign_batch on the host, CP-SAT
    concurrently on threads. assign.time_limit_s bounds the solve of the step's programs (after
    their costs), host fallback included.
    """

    def __init__(self, cfg: AssignConfig):
        self.cfg = cfg
        self.solver = cfg.solver
        if self.solver == "batched" and unsupported(cfg) is not None:
            raise ValueError(f"assign.solver=batched does not cover {unsupported(cfg)}; set assign.solver=host")
        self._threads = ThreadPoolExecutor(max_workers=cfg.num_threads) if cfg.num_threads > 1 else None
        self._processes: ProcessPoolExecutor | None = None
        self.left_to_host = 0  # problems the batched solver handed to the host path so far

    def _executor(self) -> Executor | None:
        if self.cfg.workers == 0:
            return self._threads
        if self._processes is None:  # started on first need; spawn: the trainer's process holds CUDA state
            ctx = multiprocessing.get_context("spawn")
            self._processes = ProcessPoolExecutor(max_workers=self.cfg.workers, mp_context=ctx)
        return self._processes

    def split(self, outputs: MapOutputs, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, MaskSplit]:
        logits, points, sample = _problems(outputs, batch)
        p, q, n = points.shape[:3]
        split = split_predictions(points.reshape(p * q, n, 2), logits.reshape(p * q, -1), batch.bev_mask,
                                  sample.repeat_interleave(q))  # fmt: skip
        return logits, points, sample, split

    def __call__(self, outputs: MapOutputs, batch: Batch) -> Matchings:
        logits, points, sample, split = self.split(outputs, batch)
        k = self.cfg.max_subset_size
        pb = problem_batch(logits, points, sample, batch.label_classes, batch.label_points, split, self.cfg.cost, k)
        swapped = None
        if self.cfg.single_piece_o2m:  # masked_o2o: one observed piece may take one border label, no point L1
            piece, one = masked_o2o.piece_costs(logits, points, sample, batch.label_classes, batch.label_points,
                                                split, self.cfg.cost)  # fmt: skip
            touches = masked_o2o.labels_touching_border(batch.label_points, batch.label_classes, batch.bev_mask)
            pb, swapped = masked_o2o.fold(pb, piece, one, touches, sample)
        matchings = self._solve(pb, outputs.num_layers, batch.size, batch.label_classes.shape[1], points.device)
        return unfold_single_pieces(matchings, swapped) if swapped is not None else matchings

    def _solve(self, pb: ProblemBatch, layers: int, bsz: int, g: int, device: torch.device) -> Matchings:
        k = self.cfg.max_subset_size
        deadline = Deadline.after(self.cfg.time_limit_s)  # the programs' solve, host fallback included
        if self.solver == "host":
            results = assign_batch(pb.to_problems(), self.cfg, self._threads, deadline)
            masked = (pb.sub_count == 0).cpu().numpy()
            nested = [[Matching(results[layer * bsz + b], masked[layer * bsz + b]) for b in range(bsz)]
                      for layer in range(layers)]  # fmt: skip
            return Matchings.from_results(nested, g, k, device)
        sol = solve_batch(pb, self.cfg)
        left = torch.nonzero(sol.needs_host).flatten().tolist()  # synchronises: which problems are left
        if left:
            self.left_to_host += len(left)
            results = _host_results(pb.to_problems(left), self.cfg, self._executor(), deadline)
            sol = _patch(sol, left, results, k, g)
        return _matchings(sol, pb, layers, bsz)


def resolved_solver(cfg: AssignConfig, device: torch.device | str) -> str:
    """assign.solver with auto resolved: batched on CUDA; on a CPU batched for the plain assignment (one
    kernel launch), host for the mask-aware one (numpy per problem beats the padded tensors there)."""
    if cfg.solver != "auto":
        return cfg.solver
    if not cfg.mask_aware:
        return "batched"
    return "batched" if torch.device(device).type == "cuda" and unsupported(cfg) is None else "host"


def make_assigner(cfg: AssignConfig, device: torch.device | str = "cpu") -> Assigner:
    """The assigner of cfg for predictions on `device` (which decides solver auto)."""
    solver = resolved_solver(cfg, device)
    if not cfg.mask_aware:
        return HungarianAssigner(cfg.cost, solver)
    return MaskAwareAssigner(dataclasses.replace(cfg, solver=solver))
