"""A prediction's one observed piece matched like a one-to-many match (the paper's |S^i| = |J| = 1 case).

The paper's one-to-many cost c_o2m(S^i, J) is defined whenever |S^i| = |J| (Sec. 3.2), so a
prediction whose unmasked part is a single subsegment may take one label through that piece,
at the piece's cost c_o2o(s, g), as a one-to-many match: class target and the masked rendered
Dice, no point L1. The reference implementation does the same by taking, per (prediction, label),
the cheaper of the whole prediction's cost and the single piece's cost against labels touching the
border of the observed area, and dropping the point loss of the pairs where the piece won.

Without it, that prediction can only be matched one-to-one as a whole, and the point L1 pulls all of
it onto the label, which is only the observed piece: correct elements that run out of the observed
corridor are trained to end where the observation ends. Boundaries are the longest elements and the
ones the corridor cuts most, so they shrank most; on the full-range metric they then miss (issue 20's
boundary collapse; scripts/diagnose_assignment.py measures the pull on a perfect model).

Only labels that touch the border of the observed area (an observed cell next to an unobserved one,
the range's own edge not counting) take a piece match: a label that ends inside the observed area is
whole, and keeps the whole-prediction match. `fold` changes a ProblemBatch's one-to-one cost table
(so both solvers, batched and host, and every path of the host one: Hungarian fast path, bound,
search, CP-SAT, solve the paper's program with the |J| = 1 variables);
mapping.train.assign.matching.unfold_single_pieces reports the pairs where the piece won as
one-to-many matches of that one label. The piece's cost is its c_o2o as a prediction (mapping.train.assign.costs.problem_batch without a split: class, point and Dice terms);
ProblemBatch's slots only hold the pieces of predictions with 2..K of them.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F

from mapping.geometry import MaskSplit
from mapping.train.assign.config import CostConfig
from mapping.train.assign.costs import problem_batch
from mapping.train.assign.problem import ProblemBatch

BORDER_MARGIN_CELLS = 1  # a label point this many mask cells from a border cell touches it (resampling slack)


def border_cells(mask: torch.Tensor, margin: int = BORDER_MARGIN_CELLS) -> torch.Tensor:
    """(B, H, W) bool observed masks -> observed cells with an unobserved 8-neighbour (cells outside the
    range count as observed), grown by `margin` cells."""
    unobserved = (~mask).float()[:, None]
    near_unobserved = F.max_pool2d(unobserved, 3, stride=1, padding=1)[:, 0] > 0  # zero padding: outside = observed
    border = mask & near_unobserved
    if margin > 0:
        k = 2 * margin + 1
        border = F.max_pool2d(border.float()[:, None], k, stride=1, padding=margin)[:, 0] > 0
    return border


def labels_touching_border(label_points: torch.Tensor, label_classes: torch.Tensor, mask: torch.Tensor,
                           margin: int = BORDER_MARGIN_CELLS) -> torch.Tensor:  # fmt: skip
    """(B, G) bool: label g of sample b (points (B, G, L, 2) normalised (u, v); class -1 = padding) has a
    point on a border cell of its sample's mask (B, H, W) (rows along -x, columns along -y)."""
    bsz, g = label_classes.shape
    if g == 0:
        return torch.zeros((bsz, 0), dtype=torch.bool, device=mask.device)
    border = border_cells(mask, margin)
    h, w = mask.shape[1:]
    pts = label_points.to(mask.device).float()
    rows = ((1.0 - pts[..., 0]) * h).floor().long().clamp(0, h - 1)
    cols = ((1.0 - pts[..., 1]) * w).floor().long().clamp(0, w - 1)
    batch = torch.arange(bsz, device=mask.device)[:, None, None].expand_as(rows)
    return border[batch, rows, cols].any(-1) & (label_classes.to(mask.device) >= 0)


def single_pieces(points: torch.Tensor, split: MaskSplit) -> tuple[torch.Tensor, torch.Tensor]:
    """points (P, Q, L, 2) and their split (over points.reshape(P Q, L, 2)) -> (P, Q, L, 2) with the one observed
    piece in place of each prediction the mask cuts into exactly one piece, and (P, Q) bool: those predictions."""
    p, q, n = points.shape[:3]
    one = (split.num_pieces == 1) & ~split.uncut  # (P Q,)
    src = split.source.long()
    take = one[src]
    flat = points.detach().reshape(p * q, n, 2).clone()
    flat[src[take]] = split.points[take].to(flat.dtype)
    return flat.view(p, q, n, 2), one.view(p, q)


def piece_costs(
    logits: torch.Tensor, points: torch.Tensor, sample: torch.Tensor, label_classes: torch.Tensor,
    label_points: torch.Tensor, split: MaskSplit, cfg: CostConfig,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """(P, Q, G) c_o2o of each single-piece prediction's piece (its whole cost elsewhere) and (P, Q) bool:
    the predictions with one piece. The arguments are problem_batch's."""
    pieces, one = single_pieces(points, split)
    return problem_batch(logits, pieces, sample, label_classes, label_points, None, cfg, 0).o2o_cost, one


def fold(pb: ProblemBatch, piece_cost: torch.Tensor, one: torch.Tensor, touches: torch.Tensor,
         sample: torch.Tensor) -> tuple[ProblemBatch, torch.Tensor]:  # fmt: skip
    """The batch with the single-piece cost where it is lower, and (P, Q, G) bool: where it is (those pairs, if
    matched, are one-to-many matches of one label). piece_cost, one: piece_costs'; touches (B, G): labels touching
    their sample's observed border (labels_touching_border); sample (P,): each problem's sample."""
    near = touches.to(pb.o2o_cost.device)[sample.to(pb.o2o_cost.device).long()]  # (P, G)
    swapped = one[..., None] & near[:, None, :] & (piece_cost < pb.o2o_cost)
    return dataclasses.replace(pb, o2o_cost=torch.where(swapped, piece_cost, pb.o2o_cost)), swapped
