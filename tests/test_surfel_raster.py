"""Warp surfel splatting vs its pure-torch twin, closed forms and edge cases.

Scenes stay tiny (warp's CPU backend is serial) but span several 16 x 16 tiles and two
views, so binning, tile ranges and the batched views are all exercised.
"""

import math

import numpy as np
import pytest
import torch

from engine.kernels.surfel_raster import OrthoCameras, PerspectiveCameras, render_surfels
from engine.kernels.surfel_twin import _render_surfels
from mapping.conventions import BevGrid

OUTPUTS = ("features", "depth", "alpha", "median_depth")
W, H = 40, 28  # 3 x 2 tiles, the last row and column partial


def _persp(dtype, device, views=2):
    k = torch.tensor([[30.0, 0.0, 20.0], [0.0, 30.0, 14.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    c2w = np.stack([np.eye(4)] * views)
    if views > 1:  # second view: shifted right and turned a little
        a = 0.15
        c2w[1, :3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
        c2w[1, :3, 3] = [0.4, -0.1, 0.2]
    return PerspectiveCameras.from_cam_to_world(k.expand(views, 3, 3), c2w, W, H, near=0.5, far=50.0,
                                                device=device, dtype=dtype)


GRID = BevGrid((-1.2, 1.2), (-0.8, 0.8), 0.05)  # 48 x 32 px


def _ortho(dtype, device):
    e2w = np.stack([np.eye(4)] * 2)
    a = 0.3
    e2w[1, :2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    e2w[1, :2, 3] = [0.2, -0.1]
    return OrthoCameras.bev(e2w, GRID, camera_height=10.0, device=device, dtype=dtype)


def _tensors(arrays, dtype, device):
    return [torch.tensor(np.asarray(a, dtype=np.float64), dtype=dtype, device=device) for a in arrays]


def _random_persp_scene(rng, n, dtype, device, channels=3):
    means = rng.uniform([-1.3, -0.9, 2.5], [1.3, 0.9, 6.0], size=(n, 3))
    quats = rng.standard_normal((n, 4))
    scales = rng.uniform(0.01, 0.35, size=(n, 2))  # ~0.05 .. 4 px: both branches of rho
    opac = rng.uniform(0.1, 0.95, size=n)
    feats = rng.uniform(0.0, 1.0, size=(n, channels))
    return _tensors([means, quats, scales, opac, feats], dtype, device)


def _random_ground_scene(rng, dtype, device, channels=3):
    """Jittered meshgrid on z = 0 (equal depths: ties keep surfel order) plus tilted raised surfels."""
    gx, gy = np.meshgrid(np.arange(-1.2, 1.21, 0.2), np.arange(-0.8, 0.81, 0.2), indexing="ij")
    flat = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    flat[:, :2] += rng.uniform(-0.05, 0.05, (gx.size, 2))
    raised = np.concatenate([rng.uniform([-1.2, -0.8], [1.2, 0.8], (20, 2)), rng.uniform(0.0, 0.4, (20, 1))], axis=1)
    means = np.concatenate([flat, raised])
    n = len(means)
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    quats[len(flat):] = rng.standard_normal((20, 4))
    scales = rng.uniform(0.02, 0.15, size=(n, 2))
    opac = rng.uniform(0.2, 0.95, size=n)
    feats = rng.uniform(0.0, 1.0, size=(n, channels))
    return _tensors([means, quats, scales, opac, feats], dtype, device)


def _compare(a, b, rel_l2, cos_min, atol, what):
    assert torch.isfinite(a).all(), f"{what}: non-finite values"
    a, b = a.double().flatten().cpu(), b.double().flatten().cpu()
    if b.norm() == 0:
        assert a.abs().max() <= atol, f"{what}: max abs {a.abs().max():.3g} against zeros"
        return
    rel = (a - b).norm() / b.norm()
    cos = torch.dot(a, b) / (a.norm() * b.norm()).clamp_min(1e-300)
    assert rel < rel_l2, f"{what}: relative L2 {rel:.3g}"
    assert cos > cos_min, f"{what}: cosine {cos:.12f}"
    assert (a - b).abs().max() <= atol, f"{what}: max abs {(a - b).abs().max():.3g}"


def _loss(out, rng):
    """A random linear functional of features, depth and alpha (the cotangent)."""
    total = 0.0
    for name in ("features", "depth", "alpha"):
        t = getattr(out, name)
        total = total + (t * torch.tensor(rng.standard_normal(t.shape), dtype=t.dtype, device=t.device)).sum()
    return total


def _check_against_twin(params, cams, dtype, seed=1):
    p_warp = [t.clone().requires_grad_(True) for t in params]
    p_ref = [t.clone().requires_grad_(True) for t in params]
    out = render_surfels(*p_warp, cams)
    ref = _render_surfels(*p_ref, cams)
    assert all(t.grad is None for t in p_warp)  # the forward allocates no .grad (warp's from_torch would)
    # float32: kernel and twin evaluate the same formulas in a different order (FMA
    # contraction, matmul vs explicit dot), a few ulp of values of order 1-10.
    eps = 1e-5 if dtype == torch.float32 else 1e-11
    for name in OUTPUTS:
        a, b = getattr(out, name), getattr(ref, name)
        assert a.shape == b.shape and a.dtype == dtype and a.device == params[0].device
        _compare(a, b, eps, 1 - eps, eps * max(1.0, b.abs().max().item()), name)
    _loss(out, np.random.default_rng(seed)).backward()
    _loss(ref, np.random.default_rng(seed)).backward()
    # Gradients are sums over many pixels (atomics in any order on CUDA) and the backward
    # recovers transmittance by division, which loses up to ~1e-6 relative in float32.
    geps = 2e-4 if dtype == torch.float32 else 1e-9
    for name, a, b in zip(("means", "quats", "scales", "opacities", "features"), p_warp, p_ref):
        _compare(a.grad, b.grad, geps, 1 - geps, geps * b.grad.abs().max().item(), f"grad {name}")
    return out, ref, p_warp


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_perspective_matches_twin(device, rng, dtype):
    params = _random_persp_scene(rng, 60, dtype, device)
    out, _, p = _check_against_twin(params, _persp(dtype, device), dtype)
    assert out.alpha.max() > 0.9 and (out.alpha == 0).any()  # dense in places, empty elsewhere
    assert all(g.grad.abs().max() > 1e-3 for g in p)  # every parameter receives real gradients


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_orthographic_bev_matches_twin(device, rng, dtype):
    params = _random_ground_scene(rng, dtype, device)
    out, _, p = _check_against_twin(params, _ortho(dtype, device), dtype)
    assert out.alpha.max() > 0.9
    assert all(g.grad.abs().max() > 1e-3 for g in p)


def test_many_channels(device, rng):
    params = _random_persp_scene(rng, 30, torch.float32, device, channels=16)
    out, _, _ = _check_against_twin(params, _persp(torch.float32, device, views=1), torch.float32)
    assert out.features.shape == (1, H, W, 16)


@pytest.mark.parametrize("camera", ["persp", "ortho"])
def test_gradcheck_float64(device, rng, camera):
    dt = torch.float64
    if camera == "persp":
        # one tilted surfel of a few px (ray-splat branch), one tiny one (low-pass branch)
        params = _tensors([[[0.1, 0.05, 3.0], [-0.3, 0.1, 4.0]], [[0.9, 0.3, -0.2, 0.1], [0.2, 0.9, 0.1, -0.3]],
                           [[0.35, 0.2], [0.01, 0.02]], [0.7, 0.6], [[0.8, 0.2], [0.3, 0.9]]], dt, device)
        k = torch.tensor([[[12.0, 0.0, 6.0], [0.0, 12.0, 5.0], [0.0, 0.0, 1.0]]], dtype=dt)
        cams = PerspectiveCameras(k.to(device), torch.eye(4, dtype=dt, device=device)[None], 12, 10)
    else:
        params = _tensors([[[0.1, 0.05, 0.0], [-0.1, 0.1, 0.1]], [[0.95, 0.2, -0.1, 0.1], [1.0, 0.0, 0.0, 0.0]],
                           [[0.12, 0.08], [0.01, 0.01]], [0.7, 0.6], [[0.8, 0.2], [0.3, 0.9]]], dt, device)
        cams = OrthoCameras.bev(np.eye(4), BevGrid((-0.25, 0.25), (-0.2, 0.2), 0.05), device=device, dtype=dt)
    params = [t.requires_grad_(True) for t in params]

    def fn(*p):
        out = render_surfels(*p, cams)
        return out.features, out.depth, out.alpha

    # The render is smooth in the parameters away from the 1/255 cut, the 0.99 clamp and
    # the rho3/rho2 switch, which this configuration keeps well clear of at eps = 1e-6;
    # atol/rtol are loosened from the defaults for the exp curvature over that step.
    assert torch.autograd.gradcheck(fn, params, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_blocked_twin_equals_dense_twin(rng):
    # the pixel boxes must cover every alpha >= 1/255: restricting blocks to them changes nothing
    params = _random_persp_scene(rng, 60, torch.float64, "cpu")
    cams = _persp(torch.float64, "cpu")
    dense = _render_surfels(*params, cams)
    blocked = _render_surfels(*params, cams, pixel_block=8)
    for name in OUTPUTS:
        # only the lengths of the float64 reductions differ (zero terms dropped): rounding level
        torch.testing.assert_close(getattr(dense, name), getattr(blocked, name), rtol=0, atol=1e-12, msg=name)


def test_closed_form_fronto_parallel(device):
    """Two fronto-parallel surfels on the optical axis: Gaussian profile, compositing, median."""
    dt = torch.float64
    k = torch.tensor([[[30.0, 0.0, 20.0], [0.0, 30.0, 14.0], [0.0, 0.0, 1.0]]], dtype=dt, device=device)
    cams = PerspectiveCameras(k, torch.eye(4, dtype=dt, device=device)[None], W, H)
    # centres project to (20.5, 14.5), the centre of pixel (14, 20); sigma = s f / z = 3 px
    means = torch.tensor([[0.5 / 30 * 3.0, 0.5 / 30 * 3.0, 3.0], [0.5 / 30 * 5.0, 0.5 / 30 * 5.0, 5.0]], dtype=dt)
    scales = torch.tensor([[0.3, 0.3], [0.5, 0.5]], dtype=dt)
    quats = torch.tensor([[1.0, 0, 0, 0], [1.0, 0, 0, 0]], dtype=dt)
    opac = torch.tensor([0.3, 0.6], dtype=dt)
    feats = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=dt)
    out = render_surfels(*(t.to(device) for t in (means, quats, scales, opac, feats)), cams)
    a = out.alpha[0].cpu()
    # centre pixel: T 1 -> 0.7 -> 0.28; the second surfel crosses T = 0.5
    assert a[14, 20].item() == pytest.approx(1 - 0.7 * 0.4, abs=1e-12)
    assert out.features[0, 14, 20].cpu().tolist() == pytest.approx([0.3, 0.7 * 0.6], abs=1e-12)
    assert out.depth[0, 14, 20].item() == pytest.approx((0.3 * 3 + 0.42 * 5) / 0.72, abs=1e-12)
    assert out.median_depth[0, 14, 20].item() == pytest.approx(5.0, abs=1e-12)
    # 2 px to the right: both Gaussians have sigma 3 px -> alpha_i = o_i exp(-4 / 18)
    g = math.exp(-4.0 / 18.0)
    assert a[14, 22].item() == pytest.approx(1 - (1 - 0.3 * g) * (1 - 0.6 * g), abs=1e-12)


def test_edge_on_surfel_stays_visible(device):
    """A surfel whose plane contains the camera centre is a line; the low-pass keeps it."""
    dt = torch.float64
    cams = _persp(dt, device, views=1)
    c = np.array([0.5 / 30 * 3.0, 0.5 / 30 * 3.0, 3.0])  # projects to the centre of pixel (14, 20)
    u = c / np.linalg.norm(c)
    v = np.cross(u, [1.0, 0.0, 0.0])
    v /= np.linalg.norm(v)
    rot = np.stack([u, v, np.cross(u, v)], axis=1)
    w = math.sqrt(1.0 + np.trace(rot)) / 2.0
    q = [w, (rot[2, 1] - rot[1, 2]) / (4 * w), (rot[0, 2] - rot[2, 0]) / (4 * w), (rot[1, 0] - rot[0, 1]) / (4 * w)]
    params = _tensors([[c], [q], [[0.2, 0.2]], [0.8], [[1.0, 0.5, 0.25]]], dt, device)
    out, _, p = _check_against_twin(params, cams, dt)
    assert out.alpha[0, 14, 20].item() == pytest.approx(0.8, abs=1e-6)  # rho2 = 0 at the projected centre
    assert out.alpha[0].sum() < 0.8 * 8  # a thin line, a few px of low-pass footprint
    assert all(torch.isfinite(t.grad).all() for t in p)


def test_behind_camera_and_near_plane_are_culled(device):
    dt = torch.float64
    cams = _persp(dt, device, views=1)
    # behind; straddling the near plane (0.5 m) with its disc; beyond the far plane
    params = _tensors([[[0.0, 0.0, -2.0], [0.0, 0.0, 0.6], [0.0, 0.0, 60.0]], [[1.0, 0, 0, 0], [0.7, 0.7, 0, 0],
                       [1.0, 0, 0, 0]], [[0.5, 0.5], [0.3, 0.3], [5.0, 5.0]], [0.9, 0.9, 0.9], np.ones((3, 3))],
                      dt, device)
    params = [t.requires_grad_(True) for t in params]
    out = render_surfels(*params, cams)
    assert out.alpha.abs().max() == 0 and out.features.abs().max() == 0 and out.depth.abs().max() == 0
    _loss(out, np.random.default_rng(0)).backward()
    assert all(t.grad.abs().max() == 0 for t in params)


def test_partly_outside_image(device):
    dt = torch.float64
    cams = _persp(dt, device)
    # centres beyond the corners and edges, footprints reaching into the image
    params = _tensors([[[-1.45, -1.0, 3.0], [1.45, 0.98, 3.0], [0.0, -1.05, 3.0]], [[1.0, 0, 0, 0.2]] * 3,
                       [[0.3, 0.2]] * 3, [0.9, 0.8, 0.7], np.eye(3)], dt, device)
    out, _, _ = _check_against_twin(params, cams, dt)
    assert out.alpha[0, 0, 0] > 0.05 and out.alpha[0, -1, -1] > 0.05 and out.alpha[0, 0, 20] > 0.05


def test_zero_features(device, rng):
    dt = torch.float64
    params = _random_persp_scene(rng, 20, dt, device)
    params[4] = torch.zeros_like(params[4])
    out, _, p = _check_against_twin(params, _persp(dt, device), dt)
    assert out.features.abs().max() == 0 and out.alpha.max() > 0.5
    assert p[4].grad.abs().max() > 0  # dL/df = w * dL/dfeatures does not vanish


def test_many_overlapping_surfels_terminate_early(device, rng):
    dt = torch.float64
    n = 300  # opaque surfels stacked on the axis: transmittance reaches 1e-4 after a few
    means = np.column_stack([rng.normal(0, 0.05, n), rng.normal(0, 0.05, n), rng.uniform(3.0, 4.0, n)])
    params = _tensors([means, np.tile([1.0, 0, 0, 0], (n, 1)) + rng.normal(0, 0.1, (n, 4)),
                       np.full((n, 2), 0.3), rng.uniform(0.6, 1.0, n), rng.uniform(0, 1, (n, 3))], dt, device)
    out, _, _ = _check_against_twin(params, _persp(dt, device), dt)  # opacities near 1 hit the 0.99 clamp
    # without early termination 300 layers would leave T ~ 0.4^300; the pixel stops with T >= 1e-4
    assert 0.999 < out.alpha.max().item() <= 1 - 1e-4 + 1e-12


def test_empty_views(device):
    for n in (0, 3):  # no surfels at all; surfels that no view sees
        params = _tensors([np.full((n, 3), 100.0), np.tile([1.0, 0, 0, 0], (n, 1)), np.full((n, 2), 0.1),
                           np.full(n, 0.5), np.ones((n, 4))], torch.float32, device)
        params = [t.reshape(s) for t, s in zip(params, [(n, 3), (n, 4), (n, 2), (n,), (n, 4)])]
        params = [t.requires_grad_(True) for t in params]
        out = render_surfels(*params, _persp(torch.float32, device))
        assert out.features.shape == (2, H, W, 4) and out.alpha.abs().max() == 0 and out.depth.abs().max() == 0
        out.features.sum().backward()
        assert all(t.grad is not None and t.grad.shape == t.shape and t.grad.abs().sum() == 0 for t in params)


def test_bev_pixels_follow_grid_convention(device):
    """A small surfel at ego (x, y) lands on BevGrid.xy_to_pixel; depth is camera height - z."""
    grid = BevGrid((-1.0, 1.0), (-0.6, 0.6), 0.05)
    xy = np.array([0.33, -0.41])
    params = _tensors([[[*xy, 0.25]], [[1.0, 0, 0, 0]], [[0.02, 0.02]], [0.9], [[1.0]]], torch.float64, device)
    out = render_surfels(*params, OrthoCameras.bev(np.eye(4), grid, camera_height=5.0, device=device,
                                                   dtype=torch.float64))
    assert out.alpha.shape == (1, grid.height, grid.width)
    r, c = np.floor(grid.xy_to_pixel(xy)).astype(int)
    flat = int(out.alpha[0].argmax())
    assert (flat // grid.width, flat % grid.width) == (r, c)
    assert out.depth[0, r, c].item() == pytest.approx(4.75, abs=1e-9)


def test_deterministic(device, rng):
    params = _random_ground_scene(rng, torch.float32, device)
    cams = _ortho(torch.float32, device)
    a, b = render_surfels(*params, cams), render_surfels(*params, cams)
    for name in OUTPUTS:
        assert torch.equal(getattr(a, name), getattr(b, name)), name


@pytest.mark.parametrize("used", ["features", "depth", "alpha"])
def test_gradient_of_one_output(device, rng, used):
    """Only one output in the loss: the others (and median_depth) reach the backward as None."""
    dt = torch.float64
    params = _random_persp_scene(rng, 30, dt, device)
    cams = _persp(dt, device)
    grads = []
    for render in (render_surfels, _render_surfels):
        p = [t.clone().requires_grad_(True) for t in params]
        (getattr(render(*p, cams), used) * 0.5).sum().backward()
        grads.append([torch.zeros_like(t) if t.grad is None else t.grad for t in p])  # twin: None if unused
    for a, b in zip(*grads):  # float64: rounding-level agreement, as in the twin comparisons
        _compare(a, b, 1e-9, 1 - 1e-9, 1e-9 * max(1.0, b.abs().max().item()), f"grad via {used}")


def test_key_buffer_paths_agree(device, rng):
    """Exact key buffers, padded ones (a remembered capacity) and an overflowing capacity (re-binned)."""
    from engine.kernels import surfel_binning

    params = _random_persp_scene(rng, 60, torch.float32, device)
    cams = _persp(torch.float32, device)
    config = (str(params[0].device), False, 2, W, H)
    runs = []
    for capacity in (None, 100_000, 8):  # new camera configuration, padded, overflow
        surfel_binning._KEY_CAPACITY.pop(config, None)
        if capacity is not None:
            surfel_binning._KEY_CAPACITY[config] = capacity
        p = [t.clone().requires_grad_(True) for t in params]
        out = render_surfels(*p, cams)
        _loss(out, np.random.default_rng(3)).backward()
        runs.append((out, [t.grad for t in p], surfel_binning._KEY_CAPACITY[config]))
    remembered = runs[0][2]  # the count of the exact run, rounded up
    assert runs[1][2] == remembered < 100_000  # the padded run read its count and shrank the capacity
    assert runs[2][2] == remembered > 8  # the overflowing run re-binned exactly
    for out, grads, _ in runs[1:]:
        for name in OUTPUTS:  # the padding sorts after every key: the same lists, the same image
            assert torch.equal(getattr(out, name), getattr(runs[0][0], name)), name
        for a, b in zip(grads, runs[0][1]):
            # the same sums; on CUDA the atomics add them in another order (a few ulp)
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6 * b.abs().max().item())


def test_input_validation():
    ok = _tensors([np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), np.ones((2, 2)), np.ones(2), np.ones((2, 3))],
                  torch.float32, "cpu")
    cams = _persp(torch.float32, "cpu")
    with pytest.raises(ValueError, match="quats"):
        render_surfels(ok[0], ok[1][:, :3], *ok[2:], cams)
    with pytest.raises(ValueError, match="features"):
        render_surfels(*ok[:4], ok[4][:1], cams)
    with pytest.raises(TypeError, match="opacities"):
        render_surfels(*ok[:3], ok[3].double(), ok[4], cams)
    with pytest.raises(TypeError, match="cameras"):
        render_surfels(*ok, "front")
    with pytest.raises(ValueError, match="intrinsics"):
        PerspectiveCameras(torch.eye(3), torch.eye(4)[None], 4, 4)
    with pytest.raises(ValueError, match="near"):
        PerspectiveCameras(torch.eye(3)[None], torch.eye(4)[None], 4, 4, near=0.0)
    with pytest.raises(ValueError, match="metres_per_pixel"):
        OrthoCameras(torch.eye(4)[None], 0.0, 4, 4)
