"""Training losses against hand-computed values on tiny cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mapping.conventions import BEV
from mapping.model.model import MapOutputs
from mapping.model.view_transform import DepthBins
from mapping.train.assign import AssignmentResult, SolveStatus
from mapping.train.config import LossConfig
from mapping.train.dataset import Batch
from mapping.train.losses import (
    MapCriterion,
    best_permutation,
    depth_loss,
    direction_loss_self,
    direction_loss_target,
    masked_bce,
    sigmoid_focal_loss,
)
from mapping.train.losses_raster import rendered_dice_loss
from mapping.train.assign.matching import Matching

LOG2 = math.log(2.0)


def test_focal_loss_by_hand():
    logits = torch.tensor([0.0, 0.0, 2.0, -1.0])
    targets = torch.tensor([1.0, 0.0, 1.0, 0.0])
    p2, pm1 = 1 / (1 + math.exp(-2.0)), 1 / (1 + math.exp(1.0))
    expected = [
        0.25 * 0.25 * LOG2,  # positive at p = 0.5: alpha (1 - p)^2 (-log p)
        0.75 * 0.25 * LOG2,  # negative at p = 0.5: (1 - alpha) p^2 (-log(1 - p))
        0.25 * (1 - p2) ** 2 * -math.log(p2),
        0.75 * pm1**2 * -math.log(1 - pm1),
    ]
    got = sigmoid_focal_loss(logits, targets, 0.25, 2.0)
    torch.testing.assert_close(got, torch.tensor(expected), rtol=1e-6, atol=0)


def test_best_permutation_polyline_reversed_and_polygon_shifted():
    line = torch.tensor([[0.1, 0.1], [0.2, 0.1], [0.3, 0.1]])
    pred = line.flip(0) + torch.tensor([0.05, 0.0])
    ring = torch.tensor([[0.1, 0.1], [0.2, 0.1], [0.2, 0.2], [0.1, 0.2], [0.1, 0.1]])
    shifted = torch.cat([ring[2:4], ring[:3]])  # starts at vertex 2: [v2, v3, v0, v1, v2]
    l1, perm = best_permutation(torch.stack([pred, line]), torch.stack([line, line]), torch.tensor([False, False]))
    torch.testing.assert_close(l1, torch.tensor([3 * 0.05, 0.0]))  # |du| = 0.05 at each of 3 points; exact
    torch.testing.assert_close(perm, torch.stack([line.flip(0), line]))
    l1, perm = best_permutation(shifted[None], ring[None], torch.tensor([True]))
    assert float(l1) == pytest.approx(0.0, abs=1e-7)
    torch.testing.assert_close(perm[0], shifted)


def test_direction_losses_by_hand():
    # in metres u spans 60 m and v 30 m: an edge along u is perpendicular to one along v
    along_u = torch.tensor([[[0.1, 0.5], [0.2, 0.5], [0.3, 0.5]]])
    along_v = torch.tensor([[[0.5, 0.1], [0.5, 0.2], [0.5, 0.3]]])
    assert float(direction_loss_target(along_u, along_v)) == pytest.approx(2.0)  # 2 edges, 1 - cos 90 deg
    assert float(direction_loss_target(along_u, along_u.flip(1))) == pytest.approx(4.0)  # antiparallel: 2 each
    assert float(direction_loss_target(along_u, along_u)) == pytest.approx(0.0, abs=1e-6)
    corner = torch.tensor([[[0.1, 0.5], [0.2, 0.5], [0.2, 0.7]]])  # one right angle
    assert float(direction_loss_self(corner)) == pytest.approx(1.0, abs=1e-6)
    assert float(direction_loss_self(along_u)) == pytest.approx(0.0, abs=1e-6)


def test_masked_bce_by_hand():
    logits = torch.zeros(1, 2, 2, 2)
    targets = torch.zeros(1, 2, 2, 2)
    targets[0, 0, 0, 0] = 1.0
    valid = torch.tensor([[[True, True], [False, False]]])
    # valid cells: 2 per channel x 2 channels; one positive (pos_weight 4) and 3 negatives, each log 2
    assert float(masked_bce(logits, targets, valid, 4.0)) == pytest.approx((4 + 3) * LOG2 / 4)
    with pytest.raises(ValueError, match="differ in shape"):
        masked_bce(logits, targets[:, :1], valid, 4.0)


def test_depth_loss_by_hand():
    logits = torch.zeros(1, 1, 5, 2, 2)
    logits[0, 0, 3, 0, 0] = 10.0
    target = torch.tensor([[[[3, -1], [0, -1]]]])
    expected = (-math.log(math.exp(10) / (math.exp(10) + 4)) + math.log(5)) / 2  # two valid cells
    assert float(depth_loss(logits, target)) == pytest.approx(expected, rel=1e-6)


# ---------------------------------------------------------------- the criterion on a hand-built case


def _outputs(points: torch.Tensor, logits: torch.Tensor) -> MapOutputs:
    b = points.shape[1]
    return MapOutputs(
        cls_logits=logits, points=points, bev_seg=torch.zeros(b, 3, 4, 2), pv_seg=torch.zeros(b, 1, 3, 2, 2),
        depth_logits=torch.zeros(b, 1, 3, 2, 2), depth_bins=DepthBins(1.0, 4.0, 1.0), bev_grid=BEV.with_resolution(15.0),
        feature_stride=8,
    )  # fmt: skip


def _batch(classes: torch.Tensor, points: torch.Tensor, mask: torch.Tensor) -> Batch:
    b = classes.shape[0]
    return Batch(
        tokens=tuple(f"s{i}" for i in range(b)), images=torch.zeros(b, 1, 3, 8, 8), intrinsics=torch.eye(3).expand(b, 1, 3, 3),
        cam_to_ego=torch.eye(4).expand(b, 1, 4, 4), img_aug=torch.eye(3).expand(b, 1, 3, 3), label_classes=classes,
        label_points=points, bev_seg=torch.zeros(b, 3, 4, 2), bev_seg_valid=torch.ones(b, 4, 2, dtype=torch.bool),
        bev_mask=mask, pv_seg=torch.zeros(b, 1, 3, 2, 2), pv_valid=torch.ones(b, 1, 2, 2, dtype=torch.bool),
        depth=torch.full((b, 1, 2, 2), -1), coverage=torch.ones(b),
    )  # fmt: skip


def _result(o2o, o2m=None) -> AssignmentResult:
    o2o = np.array(o2o, np.int64)
    o2m = tuple(o2m) if o2m is not None else ((),) * len(o2o)
    return AssignmentResult(o2o, o2m, (), (), 0.0, SolveStatus.HUNGARIAN)


MAP_ONLY = dict(bev_weight=0.0, pv_weight=0.0, depth_weight=0.0)


def test_criterion_cls_pts_dir_by_hand():
    label = torch.tensor([[0.2, 0.5], [0.3, 0.5], [0.4, 0.5]])
    pred = torch.stack([label.flip(0) + torch.tensor([0.0, 0.1]), label])  # q0: reversed, shifted 0.1 in v
    outputs = _outputs(pred[None, None], torch.zeros(1, 1, 2, 3))
    batch = _batch(torch.tensor([[0]]), label[None, None], torch.ones(1, 8, 4, dtype=torch.bool))
    crit = MapCriterion(LossConfig(**MAP_ONLY, dir_weight=0.5))
    losses = crit(outputs, batch, [[Matching(_result([0, -1]), np.zeros(2, bool))]])
    # focal over 2 queries x 3 classes at p = 0.5: one positive, five negatives; N_pos = 1
    assert float(losses.terms["cls"]) == pytest.approx(2.0 * 0.25 * (0.25 + 5 * 0.75) * LOG2, rel=1e-6)
    assert float(losses.terms["pts"]) == pytest.approx(3 * 0.1, rel=1e-5)  # best permutation: reversed
    assert float(losses.terms["dir"]) == pytest.approx(0.0, abs=1e-6)  # parallel to the reversed label
    assert float(losses.total) == pytest.approx(float(losses.terms["cls"] + losses.terms["pts"]), rel=1e-6)
    assert set(losses.terms) >= {"d0.cls", "d0.pts", "d0.dir", "loss"}


def test_criterion_excludes_fully_masked_unmatched_and_uses_groups_for_dice():
    label = torch.tensor([[[0.2, 0.5], [0.3, 0.5], [0.4, 0.5]], [[0.6, 0.5], [0.7, 0.5], [0.8, 0.5]]])
    pred = torch.stack([label[0], torch.tensor([[0.2, 0.45], [0.5, 0.45], [0.8, 0.45]]), label[1] * 0.5])
    outputs = _outputs(pred[None, None], torch.zeros(1, 1, 3, 3))
    mask = torch.ones(1, 16, 8, dtype=torch.bool)
    batch = _batch(torch.tensor([[0, 0]]), label[None], mask)
    # q0 one-to-one with label 0; q1 holds label 1 through a one-to-many match; q2 unmatched and fully masked
    res = _result([0, -1, -1], [(), (1,), ()])
    match = Matching(res, np.array([False, False, True]))
    cfg = LossConfig(**MAP_ONLY, dir_weight=0.0, dice_weight=1.0, dice_shape=(16, 8), cls_exclude_masked=True)
    losses = MapCriterion(cfg)(outputs, batch, [[match]])
    # two matched queries (N_pos = 2): q0 and q1 positive for class 0; q2 excluded from the focal sum
    cls = 2.0 * 0.25 * (2 * 0.25 + 4 * 0.75) * LOG2 / 2
    assert float(losses.terms["cls"]) == pytest.approx(cls, rel=1e-6)
    assert float(losses.terms["pts"]) == pytest.approx(0.0, abs=1e-6)  # q0 equals its label; q1 is o2m only
    dice = rendered_dice_loss(pred[:2], label, torch.tensor([False, False]), [(0,), (1,)], mask[0].float(), (16, 8))
    assert float(losses.terms["dice"]) == pytest.approx(float(dice.sum()) / 2, rel=1e-5)
    cfg_all = LossConfig(**MAP_ONLY, dir_weight=0.0)
    losses_all = MapCriterion(cfg_all)(outputs, batch, [[match]])
    assert float(losses_all.terms["cls"]) == pytest.approx(2.0 * 0.25 * (2 * 0.25 + 7 * 0.75) * LOG2 / 2, rel=1e-6)


@pytest.mark.parametrize("masked", [True, False])
def test_criterion_dice_of_all_layers_and_samples_matches_each_rendered_alone(masked):
    # 2 layers x 2 samples, padded labels (sample 1 has 2 of 3), o2o and o2m groups, a polygon, a
    # sample whose mask differs, a layer of sample 1 without positives: the one-pass Dice must
    # equal rendered_dice_loss called per (layer, sample) on the unpadded labels
    gen = torch.Generator().manual_seed(3)
    labels = torch.rand(2, 3, 5, 2, generator=gen) * 0.6 + 0.2
    labels[0, 1, -1] = labels[0, 1, 0]  # the ped crossing is a closed ring
    classes = torch.tensor([[0, 1, 0], [2, 2, -1]])
    pred = (labels[None, :, [0, 1, 2, 0]] + 0.03 * torch.randn(2, 2, 4, 5, 2, generator=gen)).requires_grad_()
    mask = torch.ones(2, 16, 8, dtype=torch.bool)
    mask[1, :, 4:] = False
    outputs = _outputs(pred, torch.zeros(2, 2, 4, 3))
    batch = _batch(classes, labels, mask)
    shape = (12, 6)  # != the mask's, so the mask is resized
    per_layer = [
        [Matching(_result([0, 1, -1, -1], [(), (), (2,), ()]), np.zeros(4, bool)),
         Matching(_result([-1, -1, -1, -1], [(0, 1), (), (), ()]), np.zeros(4, bool))],
        [Matching(_result([2, -1, 1, 0]), np.zeros(4, bool)),
         Matching(_result([-1, -1, -1, -1]), np.zeros(4, bool))],
    ]  # fmt: skip
    cfg = LossConfig(**MAP_ONLY, dir_weight=0.0, dice_weight=2.0, dice_shape=shape, dice_masked=masked)
    losses = MapCriterion(cfg)(outputs, batch, per_layer)
    for layer, matchings in enumerate(per_layer):
        total, num_pos = 0.0, 0
        for b, m in enumerate(matchings):
            rows = [(i, g) for i, g in enumerate(m.result.label_groups()) if g]
            num_pos += len(rows)
            if not rows:
                continue
            cls_b, pts_b = batch.labels(b)
            observed = torch.nn.functional.interpolate(mask[b][None, None].float(), size=shape, mode="bilinear")[0, 0] >= 0.5
            observed = observed.float() if masked else torch.ones(shape)
            dice = rendered_dice_loss(pred[layer, b, [i for i, _ in rows]], pts_b, cls_b == 1, [g for _, g in rows], observed, shape)
            total += float(dice.detach().sum())
        assert float(losses.terms[f"d{layer}.dice"]) == pytest.approx(2.0 * total / max(num_pos, 1), rel=1e-5)
    assert float(losses.terms["d1.dice"]) > 0.0 and float(losses.terms["d0.dice"]) > 0.0
    (grad,) = torch.autograd.grad(MapCriterion(cfg)(outputs, batch, per_layer).total, pred)
    assert float(grad[1, 1].abs().sum()) == 0.0  # layer 1 of sample 1 has no positives
    assert float(grad[0, 1, 0].abs().sum()) > 0.0  # the o2m query of layer 0, sample 1


def test_criterion_per_layer_and_no_labels():
    pred = torch.rand(2, 1, 4, 5, 2, requires_grad=True)
    outputs = _outputs(pred, torch.zeros(2, 1, 4, 3))
    batch = _batch(torch.full((1, 0), -1, dtype=torch.long), torch.zeros(1, 0, 5, 2), torch.ones(1, 8, 4, dtype=torch.bool))
    empty = Matching(_result([-1] * 4), np.zeros(4, bool))
    losses = MapCriterion(LossConfig(**MAP_ONLY, dir_mode="self"))(outputs, batch, [[empty], [empty]])
    # no labels: only the negative focal terms, over N_pos clamped to 1, for both layers
    assert float(losses.terms["d0.cls"]) == pytest.approx(2.0 * 12 * 0.75 * 0.25 * LOG2, rel=1e-6)
    assert float(losses.terms["d1.pts"]) == 0.0
    assert float(losses.terms["loss"]) == pytest.approx(2 * float(losses.terms["d0.cls"]), rel=1e-6)
    losses.total.backward()  # points stay in the graph without matches (DDP needs every output used)
    assert pred.grad is not None and float(pred.grad.abs().sum()) == 0.0
    with pytest.raises(ValueError, match="one entry per decoder layer"):
        MapCriterion(LossConfig(**MAP_ONLY))(outputs, batch, [[empty]])
