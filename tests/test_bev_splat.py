import numpy as np
import pytest
import torch

from engine.kernels import bev_splat
from engine.kernels.bev_splat import _splat_bev, splat_bev

SHAPE = (7, 5)  # BEV cells; small: warp's CPU backend runs a launch serially


def _inputs(rng, b, n, d, c, hw, shape, dtype, device, dup=True):
    """Random depth weights, features and cells, about a fifth of them dropped (-1 or beyond H W)."""
    h, w = hw
    num_cells = shape[0] * shape[1]
    prob = torch.tensor(rng.uniform(0, 1, (b, n, d, h, w)), dtype=dtype, device=device)
    context = torch.tensor(rng.standard_normal((b, n, c, h, w)), dtype=dtype, device=device)
    cells = torch.tensor(rng.integers(0, num_cells, (b, n, d, h, w)), device=device)
    drop = torch.tensor(rng.uniform(0, 1, cells.shape) < 0.2, device=device)
    dropped = torch.tensor(rng.choice([-1, num_cells, num_cells + 3], cells.shape), device=device)
    cells = torch.where(drop, dropped, cells)
    if dup:  # many frustum points of one camera cell in one BEV cell, as near the cameras
        cells[0, 0, :, 0, 0] = 3
    return prob, context, cells


def _compare(a, b, rel_l2, cos_min, atol):
    a, b = a.double().flatten(), b.double().flatten()
    rel = (a - b).norm() / b.norm().clamp_min(1e-30)
    cos = torch.dot(a, b) / (a.norm() * b.norm()).clamp_min(1e-30)
    assert rel < rel_l2, f"relative L2 {rel:.3g}"
    assert cos > cos_min, f"cosine {cos:.9f}"
    assert (a - b).abs().max() <= atol, f"max abs {(a - b).abs().max():.3g}"


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_values_and_gradients_match_twin(device, rng, dtype):
    prob, context, cells = _inputs(rng, 2, 3, 6, 5, (3, 4), SHAPE, dtype, device)
    prob.requires_grad_(True)
    context.requires_grad_(True)
    out = splat_bev(prob, context, cells, SHAPE)
    ref = _splat_bev(prob, context, cells, SHAPE)
    assert out.shape == (2, 5, *SHAPE) and out.dtype == dtype and out.device == prob.device
    assert out.is_contiguous()
    # Each BEV cell sums tens of products in another order than index_add_ (atomics in any
    # order on CUDA): a few ulp of the largest partial sum, ~1e-6 relative in float32.
    eps = 1e-5 if dtype == torch.float32 else 1e-12
    _compare(out, ref, rel_l2=eps, cos_min=1 - eps, atol=eps * ref.abs().max().item())

    cot = torch.tensor(rng.standard_normal(out.shape), dtype=dtype, device=device)
    g_out = torch.autograd.grad(out, (prob, context), cot)
    g_ref = torch.autograd.grad(ref, (prob, context), cot)
    for name, a, r in zip(("prob", "context"), g_out, g_ref):
        # grad_prob sums C = 5 products, grad_context D = 6: the same few-ulp argument.
        _compare(a, r, rel_l2=eps, cos_min=1 - eps, atol=eps * r.abs().max().item())
        assert r.abs().max() > 0.1, name  # real gradients are exercised


def test_matches_an_explicit_loop(device, rng):
    prob, context, cells = _inputs(rng, 2, 2, 3, 2, (2, 3), SHAPE, torch.float64, device)
    out = splat_bev(prob, context, cells, SHAPE).cpu()
    num_cells = SHAPE[0] * SHAPE[1]
    ref = torch.zeros(2, 2, num_cells, dtype=torch.float64)
    p, x, q = prob.cpu(), context.cpu(), cells.cpu()
    for idx in np.ndindex(*q.shape):
        cell = int(q[idx])
        if 0 <= cell < num_cells:
            bi, ni, _, hi, wi = idx
            ref[bi, :, cell] += p[idx] * x[bi, ni, :, hi, wi]
    # float64, the same sums in another order
    torch.testing.assert_close(out.flatten(2), ref, atol=1e-12, rtol=0)


@pytest.mark.parametrize("block", [1, 2])
def test_channel_blocks(device, rng, monkeypatch, block):
    # CUDA runs a thread per channel (block 1), the CPU a thread per camera cell (block C);
    # every block size, one that does not divide C included, must give the same sums.
    monkeypatch.setattr(bev_splat, "_channel_block", lambda _device, _channels: block)
    prob, context, cells = _inputs(rng, 2, 2, 4, 5, (2, 3), SHAPE, torch.float64, device)
    prob.requires_grad_(True)
    context.requires_grad_(True)
    out, ref = splat_bev(prob, context, cells, SHAPE), _splat_bev(prob, context, cells, SHAPE)
    cot = torch.tensor(rng.standard_normal(out.shape), device=device)
    # float64: the same sums in another order
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=0)
    for g, r in zip(torch.autograd.grad(out, (prob, context), cot), torch.autograd.grad(ref, (prob, context), cot)):
        torch.testing.assert_close(g, r, atol=1e-12, rtol=0)


def test_gradcheck_float64(device, rng):
    prob, context, cells = _inputs(rng, 2, 2, 3, 2, (2, 2), (3, 2), torch.float64, device)
    inputs = (prob.requires_grad_(True), context.requires_grad_(True))
    # The splat is bilinear in (prob, context): central differences are exact up to
    # rounding, so gradcheck's float64 defaults hold.
    assert torch.autograd.gradcheck(lambda p, x: splat_bev(p, x, cells, (3, 2)), inputs)


def test_half_inputs_accumulate_in_float32(device, rng):
    prob, context, cells = _inputs(rng, 1, 2, 4, 3, (2, 3), SHAPE, torch.float32, device)
    context = context.half().requires_grad_(True)
    out = splat_bev(prob, context, cells, SHAPE)
    assert out.dtype == torch.float32
    out.sum().backward()
    assert context.grad.dtype == torch.float16
    ref = _splat_bev(prob, context.detach().float(), cells, SHAPE)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)  # float32 sums of the same values


def test_dropped_points_and_batch_separation(device):
    prob = torch.ones(2, 1, 3, 1, 1, device=device, requires_grad=True)
    context = torch.tensor([1.0, 10.0], device=device).view(2, 1, 1, 1, 1).requires_grad_(True)
    num_cells = SHAPE[0] * SHAPE[1]
    cells = torch.tensor([[4, -1, num_cells], [4, 4, 0]], device=device).view(2, 1, 3, 1, 1)
    out = splat_bev(prob, context, cells, SHAPE).flatten(1)
    expect = torch.zeros(2, num_cells, device=device)
    expect[0, 4], expect[1, 4], expect[1, 0] = 1.0, 20.0, 10.0
    torch.testing.assert_close(out, expect, atol=0, rtol=0)
    out.backward(torch.arange(num_cells, dtype=torch.float32, device=device).expand(2, -1))
    torch.testing.assert_close(prob.grad.flatten(), torch.tensor([4.0, 0, 0, 40, 40, 0], device=device))
    torch.testing.assert_close(context.grad.flatten(), torch.tensor([4.0, 8.0], device=device))


def test_only_the_needed_gradient(device, rng):
    prob, context, cells = _inputs(rng, 1, 1, 2, 2, (2, 2), SHAPE, torch.float32, device)
    context.requires_grad_(True)
    splat_bev(prob, context, cells, SHAPE).sum().backward()
    assert prob.grad is None and context.grad.shape == context.shape


def test_empty_cameras(device):
    prob = torch.zeros(1, 0, 3, 2, 2, device=device, requires_grad=True)
    context = torch.zeros(1, 0, 4, 2, 2, device=device, requires_grad=True)
    out = splat_bev(prob, context, torch.zeros(1, 0, 3, 2, 2, dtype=torch.long, device=device), SHAPE)
    assert out.shape == (1, 4, *SHAPE) and torch.all(out == 0)
    out.sum().backward()
    assert prob.grad.shape == prob.shape and context.grad.shape == context.shape


def test_input_validation():
    prob, context = torch.zeros(1, 2, 3, 4, 5), torch.zeros(1, 2, 6, 4, 5)
    cells = torch.zeros(1, 2, 3, 4, 5, dtype=torch.long)
    with pytest.raises(TypeError, match="depth_prob"):
        splat_bev(prob.numpy(), context, cells, SHAPE)
    with pytest.raises(ValueError, match="context"):
        splat_bev(prob, context[0], cells, SHAPE)
    with pytest.raises(TypeError, match="context"):
        splat_bev(prob, context.long(), cells, SHAPE)
    with pytest.raises(TypeError, match="cells"):
        splat_bev(prob, context, cells.float(), SHAPE)
    with pytest.raises(ValueError, match="depth_prob"):
        splat_bev(prob[..., :4], context, cells, SHAPE)
    with pytest.raises(ValueError, match="cells"):
        splat_bev(prob, context, cells[:, :, :2], SHAPE)
    with pytest.raises(ValueError, match="shape"):
        splat_bev(prob, context, cells, (0, 4))
    with pytest.raises(ValueError, match="shape"):
        splat_bev(prob, context, cells, (7.5, 4))
