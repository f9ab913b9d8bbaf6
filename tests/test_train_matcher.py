"""One-to-one Hungarian matching against brute force, permutation invariance, the assigner interface."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from mapping.conventions import BEV, MapClass
from mapping.model.model import MapOutputs
from mapping.model.view_transform import DepthBins
from mapping.train.assign import CostConfig, SolveStatus
from mapping.train.assign.costs import element_costs
from mapping.train.assign.matching import HungarianAssigner, hungarian_match

L = 6


def _labels(g: torch.Generator, classes: list[int]) -> torch.Tensor:
    pts = torch.rand(len(classes), L, 2, generator=g)
    for k, c in enumerate(classes):
        if c == MapClass.PED_CROSSING:
            pts[k, -1] = pts[k, 0]  # closed ring
    return pts


def _brute_force(cost: np.ndarray) -> float:
    """Minimum total cost over every one-to-one matching of min(Q, G) pairs."""
    q, g = cost.shape
    if q >= g:
        return min(sum(cost[p[j], j] for j in range(g)) for p in itertools.permutations(range(q), g))
    return min(sum(cost[i, p[i]] for i in range(q)) for p in itertools.permutations(range(g), q))


@pytest.mark.parametrize("q,g,dice", [(4, 3, 0.0), (5, 5, 0.0), (3, 5, 0.0), (4, 3, 10.0)])
def test_hungarian_matches_brute_force(q, g, dice):
    cfg = CostConfig(dice_weight=dice, dice_shape=(16, 8))
    for seed in range(5):
        gen = torch.Generator().manual_seed(seed)
        classes = torch.randint(0, 3, (g,), generator=gen)
        labels = _labels(gen, classes.tolist())
        logits, points = torch.randn(q, 3, generator=gen), torch.rand(q, L, 2, generator=gen)
        res = hungarian_match(logits, points, classes, labels, cfg)
        cost = element_costs(logits, points, classes, labels, cfg).double().numpy()
        assert res.cost == pytest.approx(_brute_force(cost), rel=1e-9)
        matched = res.o2o[res.o2o >= 0]
        assert len(matched) == min(q, g) and len(set(matched.tolist())) == len(matched)  # one-to-one
        assert sorted(res.unassigned) == sorted(set(range(g)) - set(matched.tolist()))
        assert res.cost == pytest.approx(sum(cost[i, j] for i, j in enumerate(res.o2o) if j >= 0), rel=1e-12)
        assert res.status == SolveStatus.HUNGARIAN


def test_point_cost_is_permutation_invariant():
    gen = torch.Generator().manual_seed(3)
    line = torch.rand(1, L, 2, generator=gen)
    ring = _labels(gen, [MapClass.PED_CROSSING])
    shifted = torch.cat([ring[:, 2:-1], ring[:, :3]], dim=1)  # start at vertex 2, still closed
    cfg = CostConfig(dice_weight=0.0)
    logits = torch.zeros(1, 3)
    for pred, label, cls in ((line, line.flip(1), 0), (shifted, ring, 1)):
        c = element_costs(logits, pred, torch.tensor([cls]), label, cfg)
        c_self = element_costs(logits, label, torch.tensor([cls]), label, cfg)
        torch.testing.assert_close(c, c_self, rtol=0, atol=1e-6)  # same element in another order: same cost


def test_assigner_per_layer_and_sample_with_empty_sample():
    gen = torch.Generator().manual_seed(0)
    layers, b, q = 2, 2, 5
    outputs = MapOutputs(
        cls_logits=torch.randn(layers, b, q, 3, generator=gen), points=torch.rand(layers, b, q, L, 2, generator=gen),
        bev_seg=torch.zeros(b, 3, 4, 2), pv_seg=torch.zeros(b, 1, 3, 1, 1), depth_logits=torch.zeros(b, 1, 2, 1, 1),
        depth_bins=DepthBins(1.0, 3.0, 1.0), bev_grid=BEV.with_resolution(15.0), feature_stride=8,
    )  # fmt: skip

    class _B:  # the part of a Batch the assigner reads
        size = b
        label_classes = torch.tensor([[0, 2, 1], [-1, -1, -1]])
        label_points = _labels(gen, [0, 2, 1])[None].expand(2, -1, -1, -1)

        def labels(self, i):
            keep = self.label_classes[i] >= 0
            return self.label_classes[i][keep], self.label_points[i][keep]

    matchings = HungarianAssigner(CostConfig(dice_weight=0.0))(outputs, _B())
    assert len(matchings) == layers and all(len(row) == b for row in matchings)
    for layer in range(layers):
        assert sorted(matchings[layer][0].o2o[matchings[layer][0].o2o >= 0].tolist()) == [0, 1, 2]
        assert (matchings[layer][1].o2o == -1).all() and matchings[layer][1].result.status == SolveStatus.EMPTY
        assert not matchings[layer][0].fully_masked.any()


def test_mask_aware_assigner_matches_fragments_one_to_many():
    from mapping.train.assign import AssignConfig
    from mapping.train.assign.matching import MaskAwareAssigner

    n = 20
    u = torch.linspace(0.2, 0.8, n)
    line = torch.stack([u, torch.full((n,), 0.5)], -1)
    hidden = torch.stack([torch.linspace(0.45, 0.55, n), torch.full((n,), 0.2)], -1)
    far = torch.stack([u, torch.full((n,), 0.95)], -1)
    points = torch.stack([line, hidden, far])[None, None]  # (1 layer, 1 sample, 3, L, 2)
    logits = torch.tensor([[4.0, -4.0, -4.0], [-4.0, -4.0, -4.0], [-4.0, -4.0, -4.0]])[None, None]
    mask = torch.ones(1, 256, 128, dtype=torch.bool)
    mask[0, 102:154] = False  # x in about [-6, 6] m unobserved: cuts `line`, hides `hidden`
    frag = lambda a, b: torch.stack([torch.linspace(a, b, n), torch.full((n,), 0.5)], -1)  # noqa: E731

    class _B:
        size = 1
        bev_mask = mask
        label_classes = torch.tensor([[0, 0]])
        label_points = torch.stack([frag(0.2, 0.38), frag(0.62, 0.8)])[None]

        def labels(self, i):
            return self.label_classes[i], self.label_points[i]

    outputs = MapOutputs(
        cls_logits=logits, points=points, bev_seg=torch.zeros(1, 3, 4, 2), pv_seg=torch.zeros(1, 1, 3, 1, 1),
        depth_logits=torch.zeros(1, 1, 2, 1, 1), depth_bins=DepthBins(1.0, 3.0, 1.0), bev_grid=BEV.with_resolution(15.0),
        feature_stride=8,
    )  # fmt: skip
    cfg = AssignConfig(mask_aware=True, cost=CostConfig(dice_weight=0.0), num_threads=1)
    (m,) = MaskAwareAssigner(cfg)(outputs, _B())[0]
    assert m.fully_masked.tolist() == [False, True, False]
    assert (m.o2o == -1).all() and m.result.o2m[0] == (0, 1)  # subsegments in order along the line
    assert m.result.label_groups()[0] == (0, 1)
    # the plain assigner cannot do this: one label to the line, the other to some other query
    (plain,) = HungarianAssigner(cfg.cost)(outputs, _B())[0]
    assert sorted(plain.o2o[plain.o2o >= 0].tolist()) == [0, 1] and plain.o2o[0] >= 0
