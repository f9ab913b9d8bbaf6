"""One observed piece matched like a one-to-many match: no point L1 pulls a correct element onto its visible part."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from mapping.conventions import BEV, MASK_SPLIT_SHAPE, MapClass, normalize_points
from mapping.model.model import MapOutputs
from mapping.model.view_transform import DepthBins
from mapping.train.assign import AssignConfig, AssignmentResult, SolveStatus
from mapping.train.config import LossConfig
from mapping.train.costs import AssignmentProblem
from mapping.train.losses import MapCriterion
from mapping.train.masked_o2o import border_cells, fold, labels_touching_border, unfold
from mapping.train.matching import MaskAwareAssigner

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


def _problem(o2o, sub_owner, sub_cost):
    o2o, sub_cost = np.asarray(o2o, float), np.asarray(sub_cost, float)
    return AssignmentProblem(o2o, np.zeros(o2o.shape[1], np.int64), np.asarray(sub_owner, np.int64), sub_cost,
                             np.zeros_like(sub_cost))  # fmt: skip


def test_fold_takes_the_cheaper_piece_only_for_cut_predictions_and_border_labels():
    # prediction 0: cut, one piece (cheap against label 0); 1: uncut (its piece is itself); 2: two pieces
    prob = _problem([[9.0, 9.0], [9.0, 9.0], [9.0, 9.0]], [0, 1, 2, 2], [[1.0, 1.0], [1.0, 1.0], [1.0, 1.0], [1.0, 1.0]])
    folded, swapped = fold(prob, np.array([True, False]), np.array([True, False, True]))
    assert swapped.tolist() == [[True, False], [False, False], [False, False]]
    assert folded.o2o_cost[0].tolist() == [1.0, 9.0] and folded.o2o_cost[1:].tolist() == prob.o2o_cost[1:].tolist()
    result = AssignmentResult(np.array([0, 1, -1]), ((), (), ()), (), (), 10.0, SolveStatus.HUNGARIAN)
    back = unfold(result, swapped)
    assert back.o2o.tolist() == [-1, 1, -1] and back.o2m == ((0,), (), ()) and back.label_groups() == ((0,), (1,), ())
    assert unfold(result, np.zeros_like(swapped)) is result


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
        m = MaskAwareAssigner(cfg)(outputs, _Batch())[0][0]
        total = MapCriterion(losses)(outputs, _Batch(), [[m]]).total
        grad = torch.autograd.grad(total, outputs.points)[0][0, 0, 0]
        shrink[flag] = float(grad.norm())
        if flag:
            assert m.o2o.tolist() == [-1] and m.result.o2m == ((0,),)  # the piece took the label: one-to-many
        else:
            assert m.o2o.tolist() == [0] and m.result.o2m == ((),)  # matched whole: L1 onto the half
    assert shrink[True] == 0.0 < shrink[False]  # no point L1 (and no other point loss here) on the piece match
    assert dataclasses.replace(AssignConfig(), single_piece_o2m=False).single_piece_o2m is False
