"""Surfel optimisation and BEV render (engine.recon) on a tiny synthetic road (tests/_recon_fixtures.py)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
import torch

from engine.recon import losses as L
from engine.recon.bev import render_bev
from engine.recon.config import ReconConfig, StepEngine
from engine.recon.field import build_surfel_grid
from engine.recon.model import MASK_CLASS, SurfelModel
from engine.recon.optimize import make_reconstruction, optimise, save_checkpoint
from engine.recon.views import cull_view, cull_view_static, lidar_targets
from engine.sim.scene import ground_height_at
from mapping.conventions import BevGrid
from tests._recon_fixtures import albedo_at, lidar_points, road_class, synth_road

CFG = ReconConfig(spacing=0.2, radius=4.0, epochs=3, cull_ahead=25.0, lr_z_init=1e-3, lr_z_final=1e-4,
                  checkpoint_every=7)


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    # warp's CPU kernels are serial; torch's second thread only contends on a shared machine
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def road():
    return synth_road()


def _params(recon) -> dict[str, torch.Tensor]:
    out = {k: v.detach().clone() for k, v in recon.model.state_dict().items()}
    out.update({f"exposure.{k}": v.detach().clone() for k, v in recon.exposure.state_dict().items()})
    return out


def _z_error(model, ground) -> float:
    return float(np.abs(model.z.detach().numpy() - ground_height_at(ground, model.xy.numpy())).mean())


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="recon.spacing"):
        ReconConfig(spacing=0.0)
    with pytest.raises(ValueError, match="recon.depth_max"):
        ReconConfig(depth_min=5.0, depth_max=2.0)
    with pytest.raises(ValueError, match="recon.epochs"):
        ReconConfig(epochs=0)
    assert ReconConfig(rear_cameras=["A"]).rear_cameras == ("A",)  # OmegaConf lists become tuples


def test_model_init_matches_reference():
    grid = build_surfel_grid(np.eye(4)[None], spacing=0.1, radius=0.5)
    m = SurfelModel(grid, 6, opacity_init=0.99, scale_init=0.6)
    means, quats, scales, opac, feats = m.render_inputs()
    torch.testing.assert_close(scales, torch.full_like(scales, 0.06))
    torch.testing.assert_close(opac, torch.full_like(opac, 0.99))
    torch.testing.assert_close(feats[:, :3], torch.full_like(feats[:, :3], 0.5))
    assert (feats[:, 3:].argmax(1) == MASK_CLASS).all()  # never-seen surfels argmax to MASK
    np.testing.assert_allclose(means.detach().numpy(), grid.means)


@pytest.mark.parametrize("size", [3, 4, 5])
def test_open_mask_equals_opencv(rng, size):
    m = (rng.random((23, 31)) < 0.75).astype(np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (size, size))
    ref = cv2.dilate(cv2.erode(m, k), k)
    np.testing.assert_array_equal(L.open_mask(torch.tensor(m, dtype=torch.float32), size).numpy(), ref)


def test_pixel_losses_by_hand():
    probs = torch.tensor([[[0.1, 0.7, 0.2], [0.5, 0.25, 0.25]]])
    seg = torch.tensor([[1, 2]])
    mask = torch.tensor([[1.0, 0.0]])
    torch.testing.assert_close(L.semantic_nll(probs, seg, mask), -torch.log(torch.tensor(0.7)))
    pred, target = torch.zeros(1, 2, 3), torch.tensor([[[0.3, 0.0, 0.0], [1.0, 1.0, 1.0]]])
    torch.testing.assert_close(L.masked_l1(pred, target, mask), torch.tensor(0.1))
    assert L.masked_l1(pred, target, torch.zeros(1, 2)) == 0  # empty mask: no loss, no NaN


def test_z_regularisers_by_hand():
    z = torch.tensor([0.0, 1.0, 3.0])
    nb = torch.tensor([[1, -1, -1, -1], [2, 0, -1, -1], [-1, 1, -1, -1]])
    # surfel 0: (1-0)^2; surfel 1: ((3-1)^2 + (0-1)^2) / 2; surfel 2: (1-3)^2
    torch.testing.assert_close(L.z_smoothness(z, nb, torch.tensor([0, 1, 2])), torch.tensor(1.0 + 2.5 + 4.0))
    torch.testing.assert_close(L.z_lidar(z, torch.tensor([0.5, 1.0, 0.0]), torch.tensor([1.0, 1.0, 0.0]),
                                         torch.tensor([0, 2])), torch.tensor(0.25))


def test_lidar_targets_nearest_within_distance():
    pts = np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 2.0]])
    z, has = lidar_targets(np.array([[0.1, 0.0], [1.9, 0.1], [5.0, 0.0]]), pts, max_distance=0.5)
    np.testing.assert_array_equal(has, [True, True, False])
    np.testing.assert_allclose(z[:2], [1.0, 2.0])


def test_cull_view_keeps_the_ground_box_ahead(road):
    v = road.views  # view 0: the front camera at x = -2, looking along +x
    xy = torch.tensor([[-2.5, 0.0], [-3.5, 0.0], [20.0, 19.0], [20.0, 21.0], [40.0, 0.0], [-2.0 + 24.9, 0.0]])
    assert cull_view(xy, v, 0, ahead=25.0, behind=1.0, width=40.0).tolist() == [0, 2, 5]
    # view 1 is the back camera: its box lies behind the ego
    assert cull_view(xy, v, 1, ahead=25.0, behind=1.0, width=40.0).tolist() == [0, 1]


def test_static_cull_equals_exact(road):
    """The sync-free padded culling (CUDA's default) renders and steps like the exact one (the former engine;
    tests/test_recon_fused.py covers the fused one's cull table)."""
    cfg = dataclasses.replace(CFG, engine=StepEngine(fused=False))
    exact = make_reconstruction(road.poses, road.views, cfg, static_cull=False)
    static = make_reconstruction(road.poses, road.views, cfg, static_cull=True)
    assert exact.cull_capacity is None and static.cull_capacity % 1024 == 0
    counts = [len(cull_view(exact.model.xy, road.views, i, CFG.cull_ahead, CFG.cull_behind, CFG.cull_width))
              for i in range(road.views.num_views)]
    assert max(counts) <= static.cull_capacity < max(counts) + 1024
    idx, valid = cull_view_static(exact.model.xy, road.views, 0, CFG.cull_ahead, CFG.cull_behind, CFG.cull_width,
                                  static.cull_capacity)
    assert idx[valid].tolist() == cull_view(exact.model.xy, road.views, 0, CFG.cull_ahead, CFG.cull_behind,
                                            CFG.cull_width).tolist()
    # padding repeats no index (CUDA's accumulating index_put handles each index's repeats serially)
    assert len(torch.unique(idx[~valid])) == int((~valid).sum()) > 0
    for i in (0, 5, 11):  # padding only adds exact zeros: identical on CPU
        assert torch.equal(static.step(i), exact.step(i))
    for k, v in _params(exact).items():
        assert torch.equal(_params(static)[k], v), k


def test_z_schedule_log_linear(road):
    r = make_reconstruction(road.poses, road.views, CFG)
    assert r.z_lr(0) == pytest.approx(r.extent * CFG.lr_z_init)
    assert r.z_lr(r.total_steps) == pytest.approx(r.extent * CFG.lr_z_final)
    assert r.z_lr(r.total_steps // 2) == pytest.approx(r.extent * np.sqrt(CFG.lr_z_init * CFG.lr_z_final), rel=0.05)
    assert r.extent == pytest.approx(1.1 * 2.5, rel=1e-6)  # cameras 5 m along x, mean in the middle


def test_loss_decreases(road):
    r = make_reconstruction(road.poses, road.views, CFG)

    def mean_losses():
        with torch.no_grad():
            return torch.stack([r.view_losses(i)[1] for i in range(r.views.num_views)]).mean(0)

    before = mean_losses()
    optimise(r, progress=False)
    after = mean_losses()
    assert after[0] < 0.6 * before[0], (before, after)  # total
    # rgb: colours start at 0.5 grey and move 0.008 logits a step (72 steps); measured 0.74x
    assert after[1] < 0.85 * before[1]
    assert after[2] < 0.5 * before[2]  # semantic: starts at log 6 (uniform)


def test_photometric_z_gradient_points_to_the_ground(road):
    """With true colours and classes, the summed image-loss z gradient at +-10 cm points most surfels to the ground.

    (Photometric z alone converges slowly from the flat start here: 64 x 32 px images of a
    texture blurred over 0.2 m give a narrow basin. LiDAR does the heavy lifting, below.)
    """
    r = make_reconstruction(road.poses, road.views, dataclasses.replace(CFG, spacing=0.1, smooth_weight=0.0))
    m = r.model
    xy = m.xy.numpy()
    c = np.clip(albedo_at(road.ground, xy), 0.01, 0.99)
    with torch.no_grad():
        m.rgb_logits.copy_(torch.tensor(np.log(c / (1 - c)), dtype=torch.float32))
        m.class_logits.copy_(torch.tensor(np.eye(6)[road_class(xy)] * 5, dtype=torch.float32))
    truth = torch.tensor(ground_height_at(road.ground, xy), dtype=torch.float32)
    for offset in (0.1, -0.1):
        with torch.no_grad():
            m.z.copy_(truth + offset)
        g = torch.zeros_like(m.z)
        for i in range(r.views.num_views):
            g += torch.autograd.grad(r.view_losses(i)[0], m.z)[0]
        seen = g != 0
        assert seen.sum() > 0.5 * m.num_surfels
        towards = (g[seen] > 0) == (offset > 0)
        # measured 0.95 (+) and 0.86 (-); the rest are surfels seen by a few grazing pixels
        assert towards.float().mean() > 0.8, offset
        assert (g[seen].abs() * towards).sum() > 0.9 * g[seen].abs().sum(), offset  # measured 0.99 / 0.96


def test_z_converges_to_the_ground_with_lidar(road):
    pts = lidar_points(road.ground, np.random.default_rng(1))
    # z rate 5e-3 x extent: 72 steps must move surfels 0.1-0.2 m
    r = make_reconstruction(road.poses, road.views, dataclasses.replace(CFG, lr_z_init=5e-3, lr_z_final=5e-4),
                            lidar_points=pts)
    assert r.use_lidar
    before = _z_error(r.model, road.ground)
    optimise(r, progress=False)
    after = _z_error(r.model, road.ground)
    assert before > 0.1  # flat start on a 0.15 m wave and a 3 % cross slope
    assert after < 0.015, (before, after)  # measured 5.5 mm: LiDAR noise 1 cm, 4000 returns over ~170 m^2


def test_checkpoint_resume_equals_uninterrupted_and_is_deterministic(road, tmp_path):
    cfg = dataclasses.replace(CFG, epochs=2)
    straight = make_reconstruction(road.poses, road.views, cfg)
    stats = optimise(straight, progress=False)
    again = make_reconstruction(road.poses, road.views, cfg)
    optimise(again, progress=False)
    ckpt = tmp_path / "ckpt.pt"
    part = make_reconstruction(road.poses, road.views, cfg)
    assert optimise(part, ckpt, stop_after=17, progress=False).steps == 17  # mid-epoch, between checkpoints
    resumed = make_reconstruction(road.poses, road.views, cfg)
    assert optimise(resumed, ckpt, progress=False).steps == stats.steps - 17
    ref = _params(straight)
    for name, other in (("rerun", again), ("resumed", resumed)):
        got = _params(other)
        for k, v in ref.items():
            assert torch.equal(v, got[k]), f"{name}: {k} differs"
    assert resumed.step_index == straight.step_index == stats.steps
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temporary file


def test_checkpoint_of_another_config_is_refused(road, tmp_path):
    ckpt = tmp_path / "ckpt.pt"
    r = make_reconstruction(road.poses, road.views, CFG)
    r.step(0)
    save_checkpoint(ckpt, r)
    other = make_reconstruction(road.poses, road.views, dataclasses.replace(CFG, lr_rgb=0.5))
    with pytest.raises(ValueError, match=f"{ckpt}.*config"):
        optimise(other, ckpt, progress=False)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt"):
        optimise(other, tmp_path / "bad.pt", progress=False)


def test_bev_render_of_known_surfels():
    """A 4 x 2 m patch of road surfels at z = 0.3, lane class on its left half, under a pose turned 90 degrees."""
    grid_s = build_surfel_grid(np.eye(4)[None], spacing=0.1, radius=2.0)
    m = SurfelModel(grid_s, 6)
    xy = m.xy.numpy()
    keep = (np.abs(xy[:, 0]) < 1.0) & (np.abs(xy[:, 1]) < 2.0)  # world: 2 m along x, 4 m along y
    with torch.no_grad():
        m.z.fill_(0.3)
        m.opacity_logits[~torch.tensor(keep)] = -20.0
        cls = np.where(xy[:, 1] > 0, 1, 3)  # world +y = lane marking
        m.class_logits.copy_(torch.tensor(np.eye(6)[cls] * 10, dtype=torch.float32))
    pose = np.eye(4)
    pose[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # ego x = world +y, ego y = world -x
    grid = BevGrid((-3.0, 3.0), (-2.0, 2.0), 0.1)  # 60 x 40 px, padded by 5 px below
    r = render_bev(m, pose, grid, pad_px=5, camera_height=20.0)
    ego_xy = grid.cell_centres_xy()
    inside = (np.abs(ego_xy[..., 0]) < 1.8) & (np.abs(ego_xy[..., 1]) < 0.8)
    outside = (np.abs(ego_xy[..., 0]) > 2.3) | (np.abs(ego_xy[..., 1]) > 1.3)
    assert r.observed[inside].all() and not r.observed[outside].any()
    ahead = inside & (ego_xy[..., 0] > 0.3)
    behind = inside & (ego_xy[..., 0] < -0.3)
    assert (r.classes[ahead] == 1).all() and (r.classes[behind] == 3).all()
    assert (r.classes[~r.observed] == MASK_CLASS).all()
    np.testing.assert_allclose(r.height[inside], 0.3, atol=1e-4)
    assert np.isnan(r.height[outside]).all()
    inner = r.observed[5:-5, 5:-5]
    assert r.coverage == pytest.approx(inner.mean())
    np.testing.assert_allclose(r.rgb[inside], 128, atol=1)  # sigmoid(0) = 0.5 grey, divided by alpha


def test_synthetic_benchmark_scene_and_script(monkeypatch, capsys):
    """benchmarks.road at toy size, and scripts/bench_recon.py end to end on it."""
    from benchmarks.road import synthetic_road

    road = synthetic_road(length=6.0, spacing=0.25, width=64, height=18, frame_step=3.0)
    assert road.views.num_views == 3 * 6 and road.views.num_exposures == 6
    assert road.truth_z.shape == (road.grid.num_surfels,) and road.lidar_points.shape[1] == 3
    segs = road.views.segs.numpy()
    assert {1, 3, 4} <= set(np.unique(segs).tolist())  # lane, road, outside all seen
    assert (segs[:, 0] == MASK_CLASS).mean() > 0.5  # the top rows look at the horizon: nothing rendered
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "bench_recon.py"
    spec = importlib.util.spec_from_file_location("bench_recon", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    monkeypatch.setattr(bench, "SMALL", dict(length=6.0, spacing=0.25, width=64, height=18, frame_step=3.0))
    monkeypatch.setattr("sys.argv", ["bench_recon.py", "--device", "cpu", "--small", "--steps", "5", "--warmup", "1"])
    bench.main()
    out = capsys.readouterr().out
    assert "it/s" in out and "forward" in out and "fused kernels vs twins: PASS; engines agree within 0.01: PASS" in out
