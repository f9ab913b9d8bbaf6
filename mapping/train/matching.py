"""Assignment of predictions to target elements for every decoder layer and sample.

Two assigners with one interface, `assigner(outputs, batch) -> matchings[layer][sample]`:
- HungarianAssigner: MapTR's one-to-one assignment, scipy's linear_sum_assignment on
  c_o2o (mapping.train.costs.element_costs: focal class cost, permutation-invariant
  point L1 and, when its weight is > 0, the rendered-mask Dice cost).
- MaskAwareAssigner: the paper's hybrid one-to-one / one-to-many assignment: each
  prediction is split by the sample's BEV mask (mapping.geometry.split_by_mask on
  Batch.bev_mask; a prediction whose top class is ped_crossing is split as a ring), the
  costs built by mapping.train.costs.build_problems and the programs solved by
  mapping.train.assign.assign_batch.
Both evaluate the costs of every decoder layer and sample in one batched pass on the
predictions' device and copy them to the host once.
Both return AssignmentResult records (mapping.train.assign) wrapped with what the losses
need beyond the assignment: which predictions lie entirely in unobserved cells.
Costs are computed without gradients; points are the model's normalised (u, v).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from mapping.conventions import POLYGON_CLASSES
from mapping.geometry import split_by_mask
from mapping.model.model import MapOutputs
from mapping.train.assign import AssignConfig, AssignmentResult, SolveStatus, assign_batch
from mapping.train.costs import CostConfig, build_problems, element_costs
from mapping.train import masked_o2o
from mapping.train.dataset import Batch


@dataclass(frozen=True)
class Matching:
    """The assignment of one decoder layer and sample."""

    result: AssignmentResult
    fully_masked: np.ndarray  # (Q,) bool: no observed part (no subsegment); all False without a mask

    @property
    def o2o(self) -> np.ndarray:
        return self.result.o2o


class Assigner(Protocol):
    def __call__(self, outputs: MapOutputs, batch: Batch) -> list[list[Matching]]: ...


def hungarian_match(
    logits: torch.Tensor,
    points: torch.Tensor,
    label_classes: torch.Tensor,
    label_points: torch.Tensor,
    cost: CostConfig,
) -> AssignmentResult:
    """Minimum-cost one-to-one matching of Q predictions (Q, C) / (Q, L, 2) to G labels (G,) / (G, L, 2).

    min(Q, G) pairs; with more labels than predictions the rest are reported unassigned.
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


def _problem_inputs(outputs: MapOutputs, batch: Batch):
    """Every (sample, layer) pair as one problem, sample-major (p = b * layers + layer).

    Returns logits (P, Q, C), points (P, Q, L, 2), the sample of each problem and the labels per sample.
    """
    layers, bsz = outputs.num_layers, batch.size
    q, n = outputs.points.shape[2:4]
    logits = outputs.cls_logits.detach().float().transpose(0, 1).reshape(bsz * layers, q, -1)
    points = outputs.points.detach().float().transpose(0, 1).reshape(bsz * layers, q, n, 2)
    sample = [p // layers for p in range(bsz * layers)]
    classes, label_points = zip(*(batch.labels(b) for b in range(bsz))) if bsz else ((), ())
    return logits, points, sample, list(classes), list(label_points)


def _by_layer(flat: list, layers: int, bsz: int) -> list[list]:
    """Sample-major flat list -> [layer][sample]."""
    return [[flat[b * layers + layer] for b in range(bsz)] for layer in range(layers)]


class HungarianAssigner:
    """One-to-one Hungarian assignment per decoder layer and sample (the plain baseline).

    The costs of all layers and samples come from one batched pass (build_problems).
    """

    def __init__(self, cost: CostConfig):
        self.cost = cost

    def __call__(self, outputs: MapOutputs, batch: Batch) -> list[list[Matching]]:
        logits, points, sample, classes, label_points = _problem_inputs(outputs, batch)
        problems = build_problems(logits, points, sample, classes, label_points, None, None, self.cost)
        q = points.shape[1]
        flat = [Matching(_hungarian(p.o2o_cost), np.zeros(q, bool)) for p in problems]
        return _by_layer(flat, outputs.num_layers, batch.size)


def split_predictions(points: torch.Tensor, logits: torch.Tensor, masks: torch.Tensor, mask_index: torch.Tensor):
    """Observed runs (a MaskSplit) of M predictions (M, L, 2) normalised, each under masks[mask_index[m]].

    masks (K, H, W) bool; a prediction whose top class is a polygon class is split as a
    ring. A prediction left with no run (fully masked, or only runs shorter than
    MIN_SUBSEGMENT_POINTS) has num_pieces 0.
    """
    polygon = torch.tensor(sorted(POLYGON_CLASSES), device=logits.device)
    closed = torch.isin(logits.argmax(-1), polygon)
    kw = dict(normalized=True, num_points=points.shape[1], mask_index=mask_index)
    return split_by_mask(points.detach().float(), closed, masks, **kw)


class MaskAwareAssigner:
    """The hybrid assignment (paper Sec. 3.2) per decoder layer and sample.

    One batched pass splits every layer's predictions by their sample's mask and builds
    all cost matrices on the predictions' device; the programs are then solved on the
    host (assign_batch), concurrently where CP-SAT is needed.
    """

    def __init__(self, cfg: AssignConfig):
        self.cfg = cfg
        self.pool = ThreadPoolExecutor(max_workers=cfg.num_threads) if cfg.num_threads > 1 else None

    def __call__(self, outputs: MapOutputs, batch: Batch) -> list[list[Matching]]:
        logits, points, sample, classes, label_points = _problem_inputs(outputs, batch)
        p, q, n = points.shape[:3]
        mask_index = torch.tensor(sample, device=points.device).repeat_interleave(q)
        split = split_predictions(points.reshape(p * q, n, 2), logits.reshape(p * q, -1), batch.bev_mask, mask_index)
        subs = (split.points, split.source)
        problems = build_problems(logits, points, sample, classes, label_points, *subs, self.cfg.cost)
        if self.cfg.single_piece_o2m:  # mapping.train.masked_o2o: one observed piece, one label, no point L1
            touches = masked_o2o.labels_touching_border(batch.label_points, batch.label_classes, batch.bev_mask)
            touches = touches.cpu().numpy()
            cut = (~split.uncut).reshape(p, q).cpu().numpy()
            folded = [masked_o2o.fold(prob, touches[b][: prob.num_labels], cut[k])
                      for k, (prob, b) in enumerate(zip(problems, sample))]  # fmt: skip
            problems = [f[0] for f in folded]
        results = assign_batch(problems, self.cfg, self.pool)
        if self.cfg.single_piece_o2m:
            results = [masked_o2o.unfold(r, f[1]) for r, f in zip(results, folded)]
        flat = [Matching(r, prob.subsegment_counts() == 0) for r, prob in zip(results, problems)]
        return _by_layer(flat, outputs.num_layers, batch.size)


def make_assigner(cfg: AssignConfig) -> Assigner:
    return MaskAwareAssigner(cfg) if cfg.mask_aware else HungarianAssigner(cfg.cost)
