"""Fused step kernels (engine.recon.fused) against their torch twins, and the fused step against the former one."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from engine.recon import fused
from engine.recon.config import ReconConfig, StepEngine
from engine.recon.optimize import make_reconstruction
from tests._recon_fixtures import lidar_points, synth_road

N, K = 40, 6


def _params(rng, dtype, device):
    t = lambda a: torch.tensor(np.asarray(a, dtype=np.float64), dtype=dtype, device=device)  # noqa: E731
    return dict(z=t(rng.normal(0, 0.1, N)), quats=t(rng.standard_normal((N, 4))),
                log_scales=t(rng.normal(-2.5, 0.3, (N, 2))), opacity_logits=t(rng.normal(2.0, 1.0, N)),
                rgb_logits=t(rng.standard_normal((N, 3))), class_logits=t(rng.standard_normal((N, K))),
                xy=t(rng.uniform(-3, 3, (N, 2))))


def _graph(rng, device, lidar: bool):
    nb = torch.tensor(rng.integers(-1, N, (N, 4)), dtype=torch.int64, device=device)  # -1: no neighbour
    idx = torch.tensor(np.r_[rng.permutation(N)[:25], rng.integers(0, N, 7)], dtype=torch.int32, device=device)
    count = torch.tensor([25], dtype=torch.int32, device=device)  # 7 padding entries, some repeating valid ones
    lz = lh = None
    if lidar:
        lz = torch.tensor(rng.normal(0, 0.1, N), device=device)
        lh = torch.tensor((rng.uniform(size=N) < 0.6).astype(np.float64), device=device)
    return idx, count, nb, lz, lh


def _compare(a, b, rtol, what):
    assert torch.isfinite(a).all(), what
    scale = max(b.abs().max().item(), 1e-12)
    assert (a - b).abs().max().item() <= rtol * scale, f"{what}: max abs diff {(a - b).abs().max().item():.3g}"


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("lidar", [False, True])
def test_step_inputs_match_twin(device, rng, dtype, lidar):
    params = _params(rng, dtype, device)
    idx, count, nb, lz, lh = _graph(rng, device, lidar)
    if lz is not None:
        lz, lh = lz.to(dtype), lh.to(dtype)
    outs, grads = [], []
    for fn in (fused.step_inputs, fused._step_inputs):
        p = {k: v.clone().requires_grad_(k != "xy") for k, v in params.items()}
        out = fn(*p.values(), idx, count, nb, lz, lh)
        g = np.random.default_rng(5)
        loss = sum((o * torch.tensor(g.standard_normal(o.shape), dtype=dtype, device=device)).sum() for o in out)
        loss.backward()
        outs.append(out)
        grads.append([p[k].grad for k in params if k != "xy"])
    # float32: sigmoid / exp / softmax evaluated by warp and by torch differ by a few ulp
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for name, a, b in zip(("means", "quats", "scales", "opacities", "features", "z_sums"), *outs):
        _compare(a, b, tol, name)
    for name, a, b in zip(("z", "quats", "log_scales", "opacity", "rgb", "class"), *grads):
        _compare(a, b, tol, f"grad {name}")
    assert grads[0][0].abs().max() > 0 and (grads[0][3] != 0).sum() == 25  # only the 25 valid surfels move


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("normalised", [True, False])
def test_pixel_losses_match_twin(device, rng, dtype, normalised):
    H, W = 9, 11
    t = lambda a: torch.tensor(np.asarray(a, dtype=np.float64), dtype=dtype, device=device)  # noqa: E731
    feat = t(rng.uniform(0, 1, (H, W, 3 + K)))
    feat[0, 0] = 0.0  # a pixel where nothing was rendered: clamped alpha and probability
    alpha = t(rng.uniform(0.3, 1.0, (H, W)))
    alpha[0, 0] = 0.0
    ea, eb = t(rng.normal(0, 0.2, 3)), t(rng.normal(0, 0.05, 3))
    mask = t(rng.uniform(size=(H, W)) < 0.7)
    mask[0, 0] = 1.0
    image = torch.tensor(rng.integers(0, 256, (H, W, 3)), dtype=torch.uint8, device=device)
    seg = torch.tensor(rng.integers(0, K, (H, W)), dtype=torch.uint8, device=device)
    res = []
    for fn in (fused.pixel_losses, fused._pixel_losses):
        ins = [x.clone().requires_grad_(True) for x in (feat, alpha, ea, eb)]
        sums = fn(*ins, mask, image, seg, normalised)
        (sums * torch.tensor([0.7, -1.3], dtype=dtype, device=device)).sum().backward()
        res.append((sums, [torch.zeros_like(x) if x.grad is None else x.grad for x in ins]))  # twin: None if unused
    tol = 1e-5 if dtype == torch.float32 else 1e-12  # summation order of pixels differs
    _compare(res[0][0], res[1][0], tol, "sums")
    for name, a, b in zip(("feat", "alpha", "exposure_a", "exposure_b"), res[0][1], res[1][1]):
        _compare(a, b, tol, f"grad {name}")


def test_fused_gradcheck_float64(device, rng):
    params = _params(rng, torch.float64, device)
    idx, count, nb, lz, lh = _graph(rng, device, True)
    names = [k for k in params if k != "xy"]

    def f(*ps):
        out = fused.step_inputs(*ps, params["xy"], idx, count, nb, lz, lh)
        return tuple(o.sum() for o in out[:5]) + (out[5],)

    ins = [params[k].clone().requires_grad_(True) for k in names]
    assert torch.autograd.gradcheck(f, ins, eps=1e-6, atol=1e-6)
    H, W = 3, 4
    feat = torch.tensor(rng.uniform(0.1, 1, (H, W, 3 + K)), device=device, requires_grad=True)
    alpha = torch.tensor(rng.uniform(0.3, 1.0, (H, W)), device=device, requires_grad=True)
    ea = torch.tensor(rng.normal(0, 0.2, 3), device=device, requires_grad=True)
    eb = torch.tensor(rng.normal(0, 0.05, 3), device=device, requires_grad=True)
    mask = torch.ones((H, W), dtype=torch.float64, device=device)
    # the image away from the prediction: |.| stays differentiable under the gradcheck's steps
    image = torch.full((H, W, 3), 250, dtype=torch.uint8, device=device)
    seg = torch.tensor(rng.integers(0, K, (H, W)), dtype=torch.uint8, device=device)
    assert torch.autograd.gradcheck(lambda *x: fused.pixel_losses(*x, mask, image, seg, True), (feat, alpha, ea, eb),
                                    eps=1e-6, atol=1e-6)


def test_pixel_losses_input_errors():
    f = torch.zeros((4, 5, 9))
    a = torch.zeros((4, 5))
    e = torch.zeros(3)
    img = torch.zeros((4, 5, 3), dtype=torch.uint8)
    seg = torch.zeros((4, 5), dtype=torch.uint8)
    with pytest.raises(ValueError, match="mask"):
        fused.pixel_losses(f, a, e, e, torch.zeros((4, 4)), img, seg, True)
    with pytest.raises(TypeError, match="uint8"):
        fused.pixel_losses(f, a, e, e, a, img.float(), seg, True)


@pytest.fixture(scope="module")
def road():
    return synth_road()


@pytest.mark.parametrize("cull", ["table", "exact", "static"])
def test_fused_step_equals_former_step(road, cull):
    """The fused engine against the former one from the same start: losses and gradients of a view, then the
    losses of the next steps (after Adam)."""
    eng = StepEngine(cull_table_mib=2048 if cull == "table" else 0)
    cfg = ReconConfig(spacing=0.2, radius=4.0, epochs=1, cull_ahead=25.0, lr_z_init=1e-3, lr_z_final=1e-4)
    runs = []
    for e in (eng, dataclasses.replace(eng, fused=False)):
        pts = lidar_points(road.ground, np.random.default_rng(1))
        r = make_reconstruction(road.poses, road.views, dataclasses.replace(cfg, engine=e), pts,
                                static_cull=cull == "static")
        assert (r.cull is not None) == (cull == "table" and e.fused)
        view = r.order(0)[0]
        total, parts = r.view_losses(view)
        total.backward()
        grads = {k: p.grad.clone() for k, p in [*r.model.named_parameters(), *r.exposure.named_parameters()]}
        r.optimizer.zero_grad(set_to_none=True)
        losses = [r.step(r.order(0)[k]).clone() for k in range(4)]
        runs.append((parts, grads, torch.stack(losses)))
    # float32: the same sums in other orders (warp vs torch elementwise functions, atomics)
    torch.testing.assert_close(runs[0][0], runs[1][0], rtol=1e-5, atol=1e-7)
    # Flat surfels facing the cameras get rotation, scale and opacity gradients of ~1e-10 (z's are ~0.3):
    # cancellation-level sums that the ulp differences of warp's and torch's exp / sigmoid move by tens of
    # percent, so the bound is relative to the largest gradient (the kernels' own tests check those paths).
    top = max(g.abs().max().item() for g in runs[1][1].values())
    for k, g in runs[1][1].items():
        assert g.abs().max() > 0, k  # every parameter group takes part
        torch.testing.assert_close(runs[0][1][k], g, rtol=1e-4, atol=1e-6 * top, msg=k)
    # Adam's first steps move each parameter by ~lr whatever its gradient's size, so rounding-level
    # gradient differences become parameter differences of up to ~lr; the losses stay close
    torch.testing.assert_close(runs[0][2], runs[1][2], rtol=2e-3, atol=1e-5)


def test_fused_cull_paths_agree(road):
    """Cull table rows, exact culling per step and the padded list (the CUDA graph's) step alike."""
    cfg = ReconConfig(spacing=0.2, radius=4.0, epochs=1, cull_ahead=25.0)
    runs = {}
    for name, mib, static in (("table", 2048, False), ("exact", 0, False), ("static", 0, True)):
        r = make_reconstruction(road.poses, road.views, dataclasses.replace(cfg, engine=StepEngine(cull_table_mib=mib)),
                                static_cull=static)
        assert (r.cull is not None) == (name == "table") and (r.cull_capacity is None) == (name == "exact")
        runs[name] = torch.stack([r.step(i) for i in (0, 5, 11)]), r.model.z.detach().clone()
    assert torch.equal(runs["table"][0], runs["exact"][0]) and torch.equal(runs["table"][1], runs["exact"][1])
    # padding entries add zeros to the z sums: a longer reduction, rounding-level differences only
    torch.testing.assert_close(runs["static"][0], runs["exact"][0], rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(runs["static"][1], runs["exact"][1], rtol=1e-6, atol=1e-7)


def test_optimise_many_equals_one_at_a_time(road):
    """Interleaved reconstructions (the label pipeline's groups in flight) step exactly as each one alone."""
    from engine.recon.optimize import optimise, optimise_many

    cfg = ReconConfig(spacing=0.25, radius=4.0, epochs=1, cull_ahead=25.0)
    cfgs = [cfg, dataclasses.replace(cfg, seed=3, epochs=2)]  # another view order, twice the steps
    alone = [make_reconstruction(road.poses, road.views, c) for c in cfgs]
    for r in alone:  # the plain loop: every view of each epoch in the epoch's order
        for s in range(r.total_steps):
            r.step(r.order(s // r.views.num_views)[s % r.views.num_views])
    together = [make_reconstruction(road.poses, road.views, c) for c in cfgs]
    stats = optimise_many(together, progress=False)
    assert [s.steps for s in stats] == [24, 48] and [s.concurrent for s in stats] == [2, 2]
    for a, b in zip(alone, together):
        for k, v in a.model.state_dict().items():
            assert torch.equal(v, b.model.state_dict()[k]), k
        assert torch.equal(a.ema, b.ema)
    one = optimise(make_reconstruction(road.poses, road.views, cfgs[0]), progress=False)
    assert one.concurrent == 1 and one.losses == stats[0].losses
    assert type(stats[0]).from_json(stats[0].to_json()) == stats[0]
