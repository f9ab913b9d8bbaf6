"""Assignment of predictions to target elements for every decoder layer and sample.

Two assigners with one interface, `assigner(outputs, batch) -> matchings[layer][sample]`:
- HungarianAssigner: MapTR's one-to-one assignment, scipy's linear_sum_assignment on
  c_o2o (mapping.train.costs.element_costs: focal class cost, permutation-invariant
  point L1 and, when its weight is > 0, the rendered-mask Dice cost).
- MaskAwareAssigner: the paper's hybrid one-to-one / one-to-many assignment: each
  prediction is split by the sample's BEV mask (mapping.geometry.split_by_mask on
  Batch.bev_mask; a prediction whose top class is ped_crossing is split as a ring), the
  costs built by mapping.train.costs.build_problem and the program solved by
  mapping.train.assign.assign_batch, concurrently over layers and samples.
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
from mapping.train.costs import CostConfig, build_problem, element_costs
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
    c = c.double().cpu().numpy()
    if not np.isfinite(c).all():
        raise ValueError("matching cost has non-finite entries (NaN predictions?)")
    rows, cols = linear_sum_assignment(c)
    o2o = np.full(q, -1, np.int64)
    o2o[rows] = cols
    unassigned = tuple(sorted(set(range(g)) - set(cols.tolist())))
    return AssignmentResult(o2o, ((),) * q, (), unassigned, float(c[rows, cols].sum()), SolveStatus.HUNGARIAN)


class HungarianAssigner:
    """One-to-one Hungarian assignment per decoder layer and sample (the plain baseline)."""

    def __init__(self, cost: CostConfig):
        self.cost = cost

    def __call__(self, outputs: MapOutputs, batch: Batch) -> list[list[Matching]]:
        q = outputs.points.shape[2]
        out = []
        for layer in range(outputs.num_layers):
            row = []
            for b in range(batch.size):
                classes, points = batch.labels(b)
                logits = outputs.cls_logits[layer, b]
                res = hungarian_match(logits, outputs.points[layer, b], classes, points, self.cost)
                row.append(Matching(res, np.zeros(q, bool)))
            out.append(row)
        return out


def prediction_subsegments(points: torch.Tensor, logits: torch.Tensor, mask: torch.Tensor) -> tuple[list, np.ndarray]:
    """Observed runs of Q predictions (Q, L, 2) normalised under an (H, W) bool mask.

    Returns per prediction a (k, L, 2) tensor of its subsegments (k = 0 when fully masked
    or only runs shorter than MIN_SUBSEGMENT_POINTS remain) and the (Q,) fully-masked flags.
    """
    polygon = torch.tensor(sorted(POLYGON_CLASSES), device=logits.device)
    closed = torch.isin(logits.argmax(-1), polygon)
    split = split_by_mask(points.detach().float(), closed, mask, normalized=True, num_points=points.shape[1])
    counts = split.num_pieces.cpu().tolist()
    pieces = list(torch.split(split.points, counts)) if split.points.shape[0] else [split.points[:0]] * len(counts)
    return pieces, np.array([c == 0 for c in counts], dtype=bool)


class MaskAwareAssigner:
    """The hybrid assignment (paper Sec. 3.2) per decoder layer and sample, solved concurrently."""

    def __init__(self, cfg: AssignConfig):
        self.cfg = cfg
        self.pool = ThreadPoolExecutor(max_workers=cfg.num_threads) if cfg.num_threads > 1 else None

    def __call__(self, outputs: MapOutputs, batch: Batch) -> list[list[Matching]]:
        layers, bsz = outputs.num_layers, batch.size
        problems, masked = [], []
        for layer in range(layers):
            for b in range(bsz):
                logits = outputs.cls_logits[layer, b].detach().float()
                points = outputs.points[layer, b].detach().float()
                subs, fully = prediction_subsegments(points, logits, batch.bev_mask[b])
                classes, label_points = batch.labels(b)
                problems.append(build_problem(logits, points, classes, label_points, subs, self.cfg.cost))
                masked.append(fully)
        results = assign_batch(problems, self.cfg, self.pool)
        flat = [Matching(r, m) for r, m in zip(results, masked)]
        return [flat[layer * bsz : (layer + 1) * bsz] for layer in range(layers)]


def make_assigner(cfg: AssignConfig) -> Assigner:
    return MaskAwareAssigner(cfg) if cfg.mask_aware else HungarianAssigner(cfg.cost)
