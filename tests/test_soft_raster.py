import math

import numpy as np
import pytest
import torch

from engine.kernels.soft_raster import _soft_raster, soft_raster

SHAPE = (20, 16)  # small: warp's CPU backend runs a launch serially


def _elements(rng, m, n, shape, dtype, device, margin=4.0):
    """Random polylines / polygons, some vertices outside the grid (margin pixels beyond each edge)."""
    lo, hi = -margin, np.array(shape) + margin
    pts = rng.uniform(lo, hi, size=(m, n, 2))
    pts = torch.tensor(pts, dtype=dtype, device=device)
    is_polygon = torch.tensor([k % 2 == 1 for k in range(m)], device=device)
    return pts, is_polygon


def _compare(a, b, rel_l2, cos_min, atol):
    a, b = a.double().flatten(), b.double().flatten()
    rel = (a - b).norm() / b.norm().clamp_min(1e-30)
    cos = torch.dot(a, b) / (a.norm() * b.norm()).clamp_min(1e-30)
    assert rel < rel_l2, f"relative L2 {rel:.3g}"
    assert cos > cos_min, f"cosine {cos:.9f}"
    assert (a - b).abs().max() <= atol, f"max abs {(a - b).abs().max():.3g}"


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_values_and_gradients_match_twin(device, rng, dtype):
    pts, is_polygon = _elements(rng, 6, 7, SHAPE, dtype, device)
    pts.requires_grad_(True)
    out = soft_raster(pts, is_polygon, SHAPE)
    ref = _soft_raster(pts, is_polygon, SHAPE)
    assert out.shape == (6, *SHAPE) and out.dtype == dtype and out.device == pts.device
    # float32: the kernel and twin evaluate the same formula; the compiler may fuse
    # multiply-adds (FMA), so results differ by a few ulp of values in [0, 1].
    eps = 1e-5 if dtype == torch.float32 else 1e-12
    _compare(out, ref, rel_l2=eps, cos_min=1 - eps, atol=eps)

    cot = torch.tensor(rng.standard_normal(out.shape), dtype=dtype, device=device)
    (g_out,) = torch.autograd.grad(out, pts, cot)
    (g_ref,) = torch.autograd.grad(ref, pts, cot)
    # Gradients sum hundreds of pixel contributions (atomics in any order on CUDA): allow
    # accumulated rounding of ~1e-6 relative in float32; the elementwise bound scales
    # with the largest entry because every entry is such a sum.
    geps = 1e-4 if dtype == torch.float32 else 1e-10
    _compare(g_out, g_ref, rel_l2=geps, cos_min=1 - geps, atol=geps * g_ref.abs().max().item())
    assert g_ref.abs().max() > 0.1  # the test exercises real gradients


def test_gradcheck_float64(device, rng):
    pts, is_polygon = _elements(rng, 2, 4, (6, 5), torch.float64, device, margin=1.0)
    pts.requires_grad_(True)
    # The raster is C^1 in the points away from nearest-edge switches, which a random
    # configuration avoids within the finite-difference step; tolerances are gradcheck's
    # float64 defaults loosened to 1e-5 for the exp / sigmoid curvature over eps = 1e-6.
    assert torch.autograd.gradcheck(
        lambda p: soft_raster(p, is_polygon, (6, 5)), (pts,), eps=1e-6, atol=1e-5, rtol=1e-4
    )


def test_analytic_polyline_and_polygon(device):
    # a horizontal line through the centres of row 5: value 1 there, exp(-1 / tau) one row off
    line = torch.tensor([[[5.5, -3.0], [5.5, 20.0]]], dtype=torch.float64, device=device)
    out = soft_raster(line, torch.tensor([False], device=device), (10, 8), tau_line=2.0)
    np.testing.assert_allclose(out[0, 5].cpu().numpy(), 1.0, atol=1e-12)
    np.testing.assert_allclose(out[0, 6].cpu().numpy(), math.exp(-1 / 2), atol=1e-12)
    np.testing.assert_allclose(out[0, 8].cpu().numpy(), math.exp(-9 / 2), atol=1e-12)

    # a square from (2, 2) to (8, 8): inside positive, outside negative, 0.5 on the edge
    sq = [[[2.0, 2.0], [2.0, 8.0], [8.0, 8.0], [8.0, 2.0], [2.0, 2.0]]]
    sq = torch.tensor(sq, dtype=torch.float64, device=device)
    out = soft_raster(sq, torch.tensor([True], device=device), (10, 10), tau_polygon=4.0)[0].cpu()
    assert out[4, 4] == pytest.approx(1 / (1 + math.exp(-(2.5**2) / 4)), abs=1e-12)  # d = 2.5 inside
    assert out[0, 4] == pytest.approx(1 / (1 + math.exp((1.5**2) / 4)), abs=1e-12)  # d = 1.5 outside
    assert out[9, 9] == pytest.approx(1 / (1 + math.exp((1.5**2 + 1.5**2) / 4)), abs=1e-12)  # corner
    assert torch.all(out[2:8, 2:8] > 0.5) and torch.all(out[[0, 1, 8, 9]] < 0.5)


def test_closed_polygon_and_zero_length_edges(device, rng):
    # A closed ring (last == first) and repeated vertices give zero-length edges: values
    # must match the twin, and gradients once coincident vertices are summed (on a tie
    # between coincident vertices either may take the gradient).
    ring = rng.uniform(2, 14, size=(5, 2))
    pts = np.concatenate([ring[:2], ring[1:2], ring[2:], ring[:1]])  # vertex 1 doubled, closed
    pts = torch.tensor(pts[None], dtype=torch.float64, device=device).repeat(2, 1, 1).requires_grad_(True)
    is_polygon = torch.tensor([True, False], device=device)
    out = soft_raster(pts, is_polygon, SHAPE)
    ref = _soft_raster(pts, is_polygon, SHAPE)
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=0)  # float64: exact up to rounding
    cot = torch.tensor(rng.standard_normal(out.shape), device=device)
    (g_out,) = torch.autograd.grad(out, pts, cot)
    (g_ref,) = torch.autograd.grad(ref, pts, cot)

    def fold(g):  # (2, 7, 2): vertex 2 == 1 and vertex 6 == 0
        g = g.clone()
        g[:, 1] += g[:, 2]
        g[:, 0] += g[:, 6]
        return g[:, [0, 1, 3, 4, 5]]

    torch.testing.assert_close(fold(g_out), fold(g_ref), atol=1e-9, rtol=1e-9)


def test_all_points_identical(device):
    # every edge has zero length: the raster is the Gaussian of the distance to the point
    p = torch.tensor([[[3.2, 4.7]] * 4], dtype=torch.float64, device=device, requires_grad=True)
    out = soft_raster(p, torch.tensor([False], device=device), (8, 9), tau_line=2.0)
    centres = lambda n: torch.arange(n, dtype=torch.float64) + 0.5  # noqa: E731
    r, c = torch.meshgrid(centres(8), centres(9), indexing="ij")
    expect = torch.exp(-((r - 3.2) ** 2 + (c - 4.7) ** 2) / 2.0)
    torch.testing.assert_close(out[0].cpu(), expect, atol=1e-12, rtol=0)
    out.sum().backward()
    # d/dp sum exp(-|x - p|^2 / 2) = sum (x - p) exp(...); all of it lands on the first point
    grad = torch.stack([((r - 3.2) * expect).sum(), ((c - 4.7) * expect).sum()])
    torch.testing.assert_close(p.grad[0].sum(0).cpu(), grad, atol=1e-10, rtol=0)


def test_elements_outside_grid_and_enclosing_polygon(device, rng):
    far = [[[-40.0, -40.0], [-35.0, -50.0], [-45.0, -45.0], [-50.0, -38.0]]]
    far = torch.tensor(far, dtype=torch.float32, device=device)
    big = torch.tensor([[[-5.0, -5.0], [-5.0, 30.0], [30.0, 30.0], [30.0, -5.0]]], dtype=torch.float32, device=device)
    pts = torch.cat([far, far, big]).requires_grad_(True)
    is_polygon = torch.tensor([False, True, True], device=device)
    out = soft_raster(pts, is_polygon, SHAPE)
    assert torch.all(out[0] == 0) and torch.all(out[1] < 1e-30)  # far away: underflows to ~0
    assert torch.all(out[2] > 0.5)  # the grid lies inside the big polygon
    out.sum().backward()
    assert torch.all(pts.grad[:2] == 0)  # saturated: no gradient, no NaN
    assert torch.isfinite(pts.grad).all()


def test_inactive_elements_are_zero_and_get_no_gradient(device, rng):
    pts, is_polygon = _elements(rng, 5, 6, SHAPE, torch.float64, device)
    pts.requires_grad_(True)
    active = torch.tensor([True, False, True, False, True], device=device)
    out = soft_raster(pts, is_polygon, SHAPE, active=active)
    ref = _soft_raster(pts, is_polygon, SHAPE, active=active)
    full = soft_raster(pts, is_polygon, SHAPE)
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=0)
    assert torch.all(out[~active] == 0) and torch.equal(out[active], full[active])
    (grad,) = torch.autograd.grad(out, pts, torch.ones_like(out))
    (grad_ref,) = torch.autograd.grad(ref, pts, torch.ones_like(ref))
    assert torch.all(grad[~active] == 0)
    torch.testing.assert_close(grad, grad_ref, atol=1e-9, rtol=1e-9)
    with pytest.raises(ValueError, match="active"):
        soft_raster(pts, is_polygon, SHAPE, active=active[:3])


def test_empty_batch(device):
    pts = torch.zeros((0, 5, 2), device=device, requires_grad=True)
    out = soft_raster(pts, torch.zeros(0, dtype=torch.bool, device=device), SHAPE)
    assert out.shape == (0, *SHAPE)
    out.sum().backward()
    assert pts.grad.shape == (0, 5, 2)


def test_input_validation():
    pts = torch.zeros((2, 5, 2))
    ok = torch.zeros(2, dtype=torch.bool)
    with pytest.raises(TypeError, match="points"):
        soft_raster(pts.to(torch.float16), ok, SHAPE)
    with pytest.raises(ValueError, match="points"):
        soft_raster(torch.zeros((2, 5, 3)), ok, SHAPE)
    with pytest.raises(ValueError, match="points"):
        soft_raster(torch.zeros((2, 1, 2)), ok, SHAPE)
    with pytest.raises(TypeError, match="is_polygon"):
        soft_raster(pts, torch.zeros(2), SHAPE)
    with pytest.raises(ValueError, match="is_polygon"):
        soft_raster(pts, torch.zeros(3, dtype=torch.bool), SHAPE)
    with pytest.raises(ValueError, match="shape"):
        soft_raster(pts, ok, (0, 4))
    with pytest.raises(ValueError, match="tau_line"):
        soft_raster(pts, ok, SHAPE, tau_line=0.0)
