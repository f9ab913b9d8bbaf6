"""One observed piece matched like a one-to-many match: no point L1 pulls a correct element onto its visible part."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from mapping.conventions import BEV, MASK_SPLIT_SHAPE, MapClass, normalize_points
from mapping.model.model import MapOutputs
from mapping.model.view_transform import DepthBins
from mapping.train.assign import AssignConfig, AssignmentProblem, AssignmentResult, SolveStatus
from mapping.train.assign.masked_o2o import border_cells, fold, labels_touching_border
from mapping.train.assign.matching import MaskAwareAssigner, Matching, Matchings
from mapping.train.assign.matching import unfold_single_pieces as unfold
from mapping.train.assign.problem import ProblemBatch
from mapping.train.config import LossConfig
from mapping.train.losses import MapCriterion

L = 20


def _mask_left_half_observed() -> torch.Tensor:
    """(1, H, W) observed where ego y > 0 (the left half of the range; columns along -y)."""
    h, w = MASK_SPLIT_SHAPE
    mask = torch.zeros(1, h, w, dtype=torch.bool)
    mask[:, :, : w // 2] = True
    return mask


def _line(x0: float, x1: float, y: float) -> torch.Tensor:
    xy = np.stack([np.linspace(x0, x1, L), np.full(L, y)], 1)
    return torch.tensor(normalize_points(xy), dtype=torch.float32)


def test_border_cells_ignore_the_range_edge():
    mask = _mask_left_half_observed()
    border = border_cells(mask, margin=0)
    w = mask.shape[2]
    assert border[0, :, w // 2 - 1].all() and not border[0, :, : w // 2 - 1].any() and not border[0, :, w // 2 :].any()
    assert not border_cells(torch.ones(1, 8, 4, dtype=torch.bool)).any()  # all observed: no border at the edges


def test_labels_touching_the_observed_border():
    mask = _mask_left_half_observed()
    across = torch.tensor(normalize_points(np.stack([np.zeros(L), np.linspace(10, 0.05, L)], 1)), dtype=torch.float32)
    inside = _line(-20, 20, 8.0)  # along x, 8 m to the left: all in the observed half, far from its border
    pts = torch.stack([across, inside, inside])[None]
    touches = labels_touching_border(pts, torch.tensor([[2, 2, -1]]), mask)
    assert touches.tolist() == [[True, False, False]]  # padding never touches


def fold_reference(problem: AssignmentProblem, piece_cost: np.ndarray, single: np.ndarray, touches: np.ndarray):
    """The fold on one host problem: piece_cost (Q, G) the c_o2o of each prediction's single observed piece (rows
    where `single`, the predictions the mask cuts into one piece); where it is lower and the label touches the
    observed border, it replaces the whole prediction's cost. Returns the problem and (Q, G) where it did."""
    swapped = np.asarray(single, bool)[:, None] & np.asarray(touches, bool)[None, :] & (piece_cost < problem.o2o_cost)
    return dataclasses.replace(problem, o2o_cost=np.where(swapped, piece_cost, problem.o2o_cost)), swapped


def unfold_reference(result: AssignmentResult, swapped: np.ndarray) -> AssignmentResult:
    rows = np.flatnonzero(result.o2o >= 0)
    hit = rows[swapped[rows, result.o2o[rows]]]
    o2o, o2m = result.o2o.copy(), list(result.o2m)
    for i in hit:
        o2m[i], o2o[i] = (int(o2o[i]),), -1
    return dataclasses.replace(result, o2o=o2o, o2m=tuple(o2m))


def test_fold_takes_the_cheaper_piece_only_for_single_pieces_and_border_labels():
    # problem 0 (sample 0): prediction 0 has one piece, cheap against label 0 (touching) and label 1 (not);
    # prediction 1 has no single piece; problem 1 (sample 1): no label touches
    o2o = torch.full((2, 2, 2), 9.0, dtype=torch.float64)
    pb = ProblemBatch(o2o, torch.zeros((2, 2), dtype=torch.long), torch.ones((2, 2), dtype=torch.long),
                      torch.zeros((2, 2, 2, 2), dtype=torch.float64), torch.zeros((2, 2, 2, 2), dtype=torch.float64))
    piece = torch.full_like(o2o, 1.0)
    one = torch.tensor([[True, False], [True, False]])
    touches = torch.tensor([[True, False], [False, False]])
    folded, swapped = fold(pb, piece, one, touches, torch.tensor([0, 1]))
    assert swapped.tolist() == [[[True, False], [False, False]], [[False, False], [False, False]]]
    assert folded.o2o_cost[0, 0].tolist() == [1.0, 9.0] and bool((folded.o2o_cost.flatten()[1:] == 9.0).all())
    # layers 1 x B 2: sample 0's prediction 0 took label 0 (a swapped pair), prediction 1 label 1
    result = AssignmentResult(np.array([0, 1]), ((), ()), (), (), 10.0, SolveStatus.HUNGARIAN)
    empty = AssignmentResult(np.array([-1, -1]), ((), ()), (), (0, 1), 0.0, SolveStatus.EMPTY)
    m = Matchings.from_results([[Matching(result, np.zeros(2, bool)), Matching(empty, np.zeros(2, bool))]], 2, 4, "cpu")
    back = unfold(m, swapped)[0][0].result
    assert back.o2o.tolist() == [-1, 1] and back.o2m == ((0,), ()) and back.label_groups() == ((0,), (1,))
    assert unfold(m, torch.zeros_like(swapped))[0][0].result.o2o.tolist() == [0, 1]


def _outputs(points: torch.Tensor, classes: list[int]) -> MapOutputs:
    q = points.shape[0]
    logits = torch.full((1, 1, q, 3), -6.0)
    logits[0, 0, torch.arange(q), torch.tensor(classes)] = 6.0
    pts = points[None, None].clone().requires_grad_(True)
    return MapOutputs(cls_logits=logits, points=pts, bev_seg=torch.zeros(1, 3, 4, 2), pv_seg=torch.zeros(1, 1, 3, 1, 1),
                      depth_logits=torch.zeros(1, 1, 2, 1, 1), depth_bins=DepthBins(1.0, 3.0, 1.0),
                      bev_grid=BEV.with_resolution(15.0), feature_stride=8)  # fmt: skip


def test_a_correct_boundary_leaving_the_observed_area_keeps_its_length():
    """A perfect boundary across the range whose label is only its observed half (the corridor's edge cuts it):
    the piece match trains it without a point L1, where the former whole match pulled it onto the half."""
    mask = _mask_left_half_observed()
    gt = torch.tensor(normalize_points(np.stack([np.full(L, 5.0), np.linspace(14, -14, L)], 1)), dtype=torch.float32)
    label = torch.tensor(normalize_points(np.stack([np.full(L, 5.0), np.linspace(14, 0.0, L)], 1)), dtype=torch.float32)

    class _Batch:  # the part of a Batch the assigner and the criterion read
        size = 1
        label_classes = torch.tensor([[int(MapClass.BOUNDARY)]])
        label_points = label[None, None]
        bev_mask = mask
        bev_seg_valid = torch.ones(1, 4, 2, dtype=torch.bool)

        def labels(self, b):
            return self.label_classes[b], self.label_points[b]

    losses = LossConfig(dice_weight=0.0, bev_weight=0.0, pv_weight=0.0, depth_weight=0.0, dir_weight=0.0)
    shrink = {}
    for flag in (True, False):
        cfg = AssignConfig(single_piece_o2m=flag)
        outputs = _outputs(gt[None], [int(MapClass.BOUNDARY)])
        m = MaskAwareAssigner(dataclasses.replace(cfg, solver="host"))(outputs, _Batch())[0][0]
        total = MapCriterion(losses)(outputs, _Batch(), [[m]]).total
        grad = torch.autograd.grad(total, outputs.points)[0][0, 0, 0]
        shrink[flag] = float(grad.norm())
        if flag:
            assert m.o2o.tolist() == [-1] and m.result.o2m == ((0,),)  # the piece took the label: one-to-many
        else:
            assert m.o2o.tolist() == [0] and m.result.o2m == ((),)  # matched whole: L1 onto the half
    assert shrink[True] == 0.0 < shrink[False]  # no point L1 (and no other point loss here) on the piece match
    assert dataclasses.replace(AssignConfig(), single_piece_o2m=False).single_piece_o2m is False
