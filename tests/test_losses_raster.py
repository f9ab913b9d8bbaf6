import numpy as np
import pytest
import torch

from mapping.conventions import BEV, normalize_points
from mapping.train.assign.costs import focal_class_cost, point_l1_cost
from mapping.train.losses_raster import (
    masked_dice_loss,
    normalized_to_pixels,
    rendered_dice_loss,
    union_rasters,
)

SHAPE = (32, 16)  # rows along x, cols along y: square 1.875 m pixels


def _line(x0, x1, y, n=20):
    xy = np.stack([np.linspace(x0, x1, n), np.full(n, y)], 1)
    return torch.tensor(normalize_points(xy), dtype=torch.float64)


def test_normalized_to_pixels_follows_bev_grid():
    xy = np.array([[12.3, -4.1], [-29.0, 14.5]])
    grid = BEV.with_resolution(60.0 / SHAPE[0])
    uv = torch.tensor(normalize_points(xy))
    np.testing.assert_allclose(normalized_to_pixels(uv, SHAPE).numpy(), grid.xy_to_pixel(xy), atol=1e-12)


def test_union_rasters_is_pixelwise_max():
    r = torch.rand(3, 4, 5)
    out = union_rasters(r, [(0, 2), (), (1,)])
    torch.testing.assert_close(out[0], torch.maximum(r[0], r[2]))
    assert torch.all(out[1] == 0)
    torch.testing.assert_close(out[2], r[1])
    with pytest.raises(ValueError, match="groups"):
        union_rasters(r, [(3,)])


def test_masked_dice_ignores_unobserved_cells():
    pred = torch.zeros(1, 6, 6)
    target = torch.zeros(1, 6, 6)
    pred[0, :, 1] = 1.0  # the prediction continues through an unobserved region ...
    target[0, :3, 1] = 1.0  # ... where the label stops
    observed = torch.ones(6, 6, dtype=torch.bool)
    full = masked_dice_loss(pred, target, observed)
    observed[3:] = False
    masked = masked_dice_loss(pred, target, observed)
    assert full.item() == pytest.approx(1 - 6 / 9, abs=1e-4)  # 2*3 / (6 + 3)
    assert masked.item() == pytest.approx(0.0, abs=1e-4)


def test_all_masked_gives_zero_loss_and_gradient():
    pred = torch.rand(2, 5, 5, requires_grad=True)
    loss = masked_dice_loss(pred, torch.rand(2, 5, 5), torch.zeros(5, 5, dtype=torch.bool))
    assert torch.all(loss == 0)
    loss.sum().backward()
    assert torch.all(pred.grad == 0)


def test_rendered_dice_one_to_many_beats_one_to_one(device):
    # two fragments of one boundary with an unobserved gap (x in -2..4 m): a prediction
    # spanning both fits their union over observed cells better than either fragment alone
    dev = torch.device(device)
    frags = torch.stack([_line(-20, -2, 5.0), _line(4, 20, 5.0)]).to(dev)
    is_polygon = torch.tensor([False, False], device=dev)
    pred = _line(-20, 20, 5.0)[None].to(dev).requires_grad_(True)
    grid = BEV.with_resolution(60.0 / SHAPE[0])
    x = grid.cell_centres_xy()[..., 0]
    observed = torch.tensor(~((x > -2.5) & (x < 4.5)), device=dev)
    both = rendered_dice_loss(pred, frags, is_polygon, [(0, 1)], observed, SHAPE)
    one = rendered_dice_loss(pred.detach(), frags, is_polygon, [(0,)], observed, SHAPE)
    assert both.item() < 0.05 < one.item()
    both.sum().backward()
    assert torch.isfinite(pred.grad).all() and pred.grad.abs().sum() < 1e-2  # near optimum: small gradient
    shifted = (pred.detach() + torch.tensor([0.0, 0.05], dtype=torch.float64, device=dev)).requires_grad_(True)
    loss = rendered_dice_loss(shifted, frags, is_polygon, [(0, 1)], observed, SHAPE)
    loss.sum().backward()
    assert loss.item() > both.item() and shifted.grad[..., 1].sum() > 0  # gradient points back towards y = 5 m


def test_point_cost_is_permutation_invariant():
    n = 5
    square = torch.tensor([[0.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    start2 = square[[2, 3, 0, 1, 2]].flip(0)  # another start, the other direction
    assert point_l1_cost(start2[None], square[None], torch.tensor([True])).item() == pytest.approx(0.0)
    line = torch.rand(1, n, 2)
    assert point_l1_cost(line.flip(1), line, torch.tensor([False])).item() == pytest.approx(0.0, abs=1e-6)
    # a polyline is not a ring: shifting its start costs
    assert point_l1_cost(line.roll(1, 1), line, torch.tensor([False])).item() > 0.1
    shifted = square + 0.1
    assert point_l1_cost(shifted[None], square[None], torch.tensor([True])).item() == pytest.approx(0.1 * 2 * n)


def test_focal_cost_prefers_confident_class():
    logits = torch.tensor([[4.0, -4.0, -4.0], [-4.0, 4.0, -4.0]])
    c = focal_class_cost(logits, torch.tensor([0, 1]), 0.25, 2.0)
    assert c[0, 0] < c[0, 1] and c[1, 1] < c[1, 0]


def test_element_costs_combine_the_three_terms(device):
    from engine.kernels.soft_raster import _soft_raster
    from mapping.train.assign import CostConfig
    from mapping.train.assign.costs import dice_cost, element_costs

    dev = torch.device(device)
    cfg = CostConfig()
    corners = np.array([[-5.0, -3.0], [-5.0, 3.0], [5.0, 3.0], [5.0, -3.0], [-5.0, -3.0]])
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(corners, axis=0), axis=1))])
    t = np.linspace(0, arc[-1], 20)  # 19 distinct ring points, closed
    ring = np.stack([np.interp(t, arc, corners[:, 0]), np.interp(t, arc, corners[:, 1])], 1)
    labels = torch.stack([_line(-20, 20, 4.0), torch.tensor(normalize_points(ring))]).to(dev)
    classes = torch.tensor([0, 1], device=dev)
    preds = torch.stack([_line(-20, 20, 4.5), _line(-22, 18, 4.0)]).to(dev)
    logits = torch.tensor([[1.0, -2.0, -2.0], [-1.0, 0.5, -2.0]], dtype=torch.float64, device=dev)
    cost = element_costs(logits, preds, classes, labels, cfg)
    # manual: focal, ordered L1, Dice with the prediction drawn like the label's class
    cls = focal_class_cost(logits, classes, 0.25, 2.0)
    pts = point_l1_cost(preds, labels, torch.tensor([False, True], device=dev))
    px = lambda uv: normalized_to_pixels(uv, cfg.dice_shape)  # noqa: E731
    lab = _soft_raster(px(labels), classes == 1, cfg.dice_shape)
    for k in range(2):
        mode = torch.full((2,), bool(classes[k] == 1), device=dev)
        pr = _soft_raster(px(preds), mode, cfg.dice_shape).flatten(1)
        dice = dice_cost(pr, lab[k : k + 1].flatten(1))[:, 0]
        expect = 2.0 * cls[:, k] + pts[:, k] + 10.0 * dice
        torch.testing.assert_close(cost[:, k], expect, atol=1e-6, rtol=1e-6)  # float64 kernel vs twin
    assert torch.all(dice > 0.05)  # the Dice term is not vacuous for these offsets
