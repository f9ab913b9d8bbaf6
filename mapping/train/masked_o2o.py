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
whole, and keeps the whole-prediction match. `fold` changes a problem's one-to-one cost table
(so every solver path: Hungarian fast path, bound, search, CP-SAT solves the paper's program with
the |J| = 1 variables), `unfold` reports the pairs where the piece won as one-to-many matches.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F

from mapping.train.assign import AssignmentResult
from mapping.train.costs import AssignmentProblem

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


def fold(problem: AssignmentProblem, touches: np.ndarray, cut: np.ndarray) -> tuple[AssignmentProblem, np.ndarray]:
    """The problem with the single-piece cost where it is lower, and (Q, G) bool: where it is (those pairs,
    if matched, are one-to-many matches of one label). touches (G,): labels touching the observed border;
    cut (Q,): predictions the mask cuts (an uncut one's single piece is the whole prediction)."""
    q, g = problem.o2o_cost.shape
    counts = problem.subsegment_counts()
    single = np.flatnonzero((counts == 1) & np.asarray(cut, bool))
    swapped = np.zeros((q, g), dtype=bool)
    if len(single) == 0 or not np.any(touches):
        return problem, swapped
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])  # row of each prediction's first subsegment
    piece = problem.sub_cost[first[single]]  # (n, G)
    cheaper = (piece < problem.o2o_cost[single]) & np.asarray(touches, bool)[None, :]
    swapped[single] = cheaper
    cost = np.where(swapped, problem.sub_cost[np.minimum(first, len(problem.sub_cost) - 1)], problem.o2o_cost)
    return dataclasses.replace(problem, o2o_cost=cost), swapped


def unfold(result: AssignmentResult, swapped: np.ndarray) -> AssignmentResult:
    """One-to-one matches on swapped pairs become one-to-many matches of that one label."""
    rows = np.flatnonzero(result.o2o >= 0)
    hit = rows[swapped[rows, result.o2o[rows]]]
    if len(hit) == 0:
        return result
    o2o = result.o2o.copy()
    o2m = list(result.o2m)
    for i in hit:
        o2m[i] = (int(o2o[i]),)
        o2o[i] = -1
    return dataclasses.replace(result, o2o=o2o, o2m=tuple(o2m))
