"""Per-trip pose correction of multi-trip reconstructions (engine.recon.pose, recon.pose_correction)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

import mapping.labels.reconstruct as stage
from engine.kernels.surfel_raster import PerspectiveCameras, render_surfels
from engine.recon.config import ReconConfig, StepEngine
from engine.recon.optimize import make_reconstruction, optimise
from engine.recon.pose import TripLayout, TripPoses, correction_matrices
from engine.recon.pose_register import register_trips
from engine.recon.views import make_views
from mapping.configs import register_configs, to_dataclass
from mapping.data.io import read_json
from mapping.data.simulate import simulate_world
from mapping.data.synthetic import WorldConfig
from mapping.semantics.segmenters import SegmenterConfig
from tests._recon_fixtures import cam_to_ego, lidar_points, synth_road

CONF = str(Path(__file__).resolve().parents[1] / "conf")
register_configs()
CFG = ReconConfig(spacing=0.2, radius=4.0, epochs=4, cull_ahead=25.0, lr_z_init=5e-3, lr_z_final=5e-4,
                  checkpoint_every=10**6)
# trip 1's recorded frame is off by (dx, dy, yaw, dz) about the origin
OFF = np.array([0.15, -0.1, np.deg2rad(1.0), 0.05])


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _rot(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _poses(values: np.ndarray, pivots=((0.0, 0.0), (2.0, -1.0))) -> TripPoses:
    p = TripPoses(np.asarray(pivots))
    with torch.no_grad():
        p.xy[1] = torch.tensor(values[:2], dtype=torch.float32)
        p.yaw[1], p.z[1] = float(values[2]), float(values[3])
        p.xy[0] = 5.0  # trip 0 is the gauge: its parameters are ignored
    return p


def test_to_trip_is_the_inverse_correction():
    rng = np.random.default_rng(0)
    poses = _poses(np.array([0.3, -0.2, 0.1, 0.05]))
    t = poses.matrices()
    np.testing.assert_array_equal(t[0], np.eye(4))
    means = rng.normal(0, 5, size=(50, 3))
    quats = rng.normal(size=(50, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    with torch.no_grad():
        m, q = poses.to_trip(1, torch.tensor(means, dtype=torch.float32), torch.tensor(quats, dtype=torch.float32))
    inv = np.linalg.inv(t[1])
    np.testing.assert_allclose(m.numpy(), means @ inv[:3, :3].T + inv[:3, 3], atol=1e-4)
    for qi, qo in zip(quats, q.numpy()):
        np.testing.assert_allclose(_rot(qo), inv[:3, :3] @ _rot(qi), atol=1e-5)
    np.testing.assert_allclose(correction_matrices(poses.pivots.numpy(), poses.values()), t)


def test_moved_surfels_render_as_the_corrected_camera_sees_them():
    rng = np.random.default_rng(1)
    n = 400
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    means = t(np.concatenate([rng.uniform(2, 10, (n, 1)), rng.uniform(-3, 3, (n, 1)), rng.normal(0, 0.05, (n, 1))], 1))
    quats, scales = t(np.tile([1.0, 0, 0, 0], (n, 1))), t(np.full((n, 2), 0.15))
    opac, feats = t(np.full(n, 0.9)), t(rng.uniform(size=(n, 4)))
    k = np.array([[40.0, 0, 32], [0, 40.0, 16], [0, 0, 1]])
    cam = cam_to_ego(0.0, pitch=0.3)  # along +x from 1.5 m, looking down
    poses = _poses(np.array([0.2, -0.1, 0.05, 0.04]), pivots=((0, 0), (4.0, 0.5)))
    corrected = PerspectiveCameras.from_cam_to_world(k[None], (poses.matrices()[1] @ cam)[None], 64, 32, near=0.1, far=60.0)
    a = render_surfels(means, quats, scales, opac, feats, corrected)
    m, q = poses.to_trip(1, means, quats)
    b = render_surfels(m.detach(), q.detach(), scales, opac, feats,
                       PerspectiveCameras.from_cam_to_world(k[None], cam[None], 64, 32, near=0.1, far=60.0))
    assert a.alpha.sum() > 100
    np.testing.assert_allclose(b.features.numpy(), a.features.numpy(), atol=2e-4)  # float32 projections
    np.testing.assert_allclose(b.alpha.numpy(), a.alpha.numpy(), atol=2e-4)


def _two_trips(off: np.ndarray):
    """The synthetic road seen twice: trip 0 at its true poses, trip 1 (the same images) recorded in a frame
    that `off` moves (its LiDAR too)."""
    road = synth_road()
    v = road.views
    a = correction_matrices(np.zeros((1, 2)), off[None])[0]
    c2w = np.linalg.inv(v.world_to_cam.double().numpy())
    twice = lambda x: np.concatenate([x, x])  # noqa: E731
    views = make_views(twice(v.images.numpy()), twice(v.segs.numpy()), twice(v.intrinsics.double().numpy()),
                       np.concatenate([c2w, a[None] @ c2w]), np.concatenate([v.exposure, np.array(v.exposure) + 4]))
    pts = lidar_points(road.ground, np.random.default_rng(1))
    lidar = np.concatenate([pts, pts @ a[:3, :3].T + a[:3, 3]])
    layout = TripLayout(np.repeat([0, 1], v.num_views), np.array([[0.5, 0.0], [0.5, 0.0]]),
                        np.repeat([0, 1], len(pts)))
    return np.concatenate([road.poses, a[None] @ road.poses]), views, lidar, layout, a


def _misalignment(t1: np.ndarray, a: np.ndarray) -> tuple[float, float, float]:
    """(xy m at the pivot, |yaw| deg, |z| m) of trip 1's corrected frame against trip 0's."""
    e = t1 @ a
    pivot = np.array([0.5, 0.0, 0.0])
    moved = e[:3, :3] @ pivot + e[:3, 3] - pivot
    return float(np.linalg.norm(moved[:2])), abs(float(np.degrees(np.arctan2(e[1, 0], e[0, 0])))), abs(moved[2])


def test_recovers_a_known_misalignment():
    poses, views, lidar, layout, a = _two_trips(OFF)
    cfg = dataclasses.replace(CFG, pose_correction=True, pose_lr_xy=1e-2, pose_lr_yaw=1e-3, pose_lr_z=1e-2)
    r = make_reconstruction(poses, views, cfg, lidar, trips=layout)
    assert r.poses is not None and r.lidar_z.shape == (2, r.model.num_surfels)
    optimise(r, progress=False)
    before, after = _misalignment(np.eye(4), a), _misalignment(r.poses.matrices()[1], a)
    # measured (0.010 m, 0.09 deg, 0.0001 m) from (0.18 m, 1.0 deg, 0.05 m): the registration gives 0.038 m, the
    # joint optimisation the rest and the yaw in 192 steps on the CPU
    assert after[0] < 0.6 * before[0] and after[1] < 0.4 * before[1] and after[2] < 0.2 * before[2], (before, after)
    np.testing.assert_array_equal(r.poses.values()[0], 0.0)  # the gauge trip never moves


def test_registration_finds_a_shift_beyond_the_gradient_basin():
    off = np.array([-1.2, 0.8, 0.0, 0.0])  # metres: far outside the photometric basin of the 0.2 m field
    poses, views, lidar, layout, a = _two_trips(off)
    model = make_reconstruction(poses, views, CFG, lidar).model
    start = register_trips(model.means().detach(), views, layout, (CFG.cull_ahead, CFG.cull_behind, CFG.cull_width),
                           (CFG.depth_min, CFG.depth_max))
    np.testing.assert_array_equal(start[0], 0.0)
    # measured 0.019 m from 1.44 m (0.2 m raster, sub-cell peak); the road's 2 m dash period makes aliases
    # 2 m away nearly as good, the shift prior picks the nearest
    assert _misalignment(correction_matrices(layout.pivots, start)[1], a)[0] < 0.06
    still = np.zeros_like(off)
    poses, views, lidar, layout, a = _two_trips(still)
    start = register_trips(model.means().detach(), views, layout, (CFG.cull_ahead, CFG.cull_behind, CFG.cull_width),
                           (CFG.depth_min, CFG.depth_max))
    assert np.abs(start[1, :2]).max() < 0.05 and start[1, 2] == 0.0  # aligned trips stay put


def test_switched_off_or_single_trip_changes_nothing():
    poses, views, lidar, layout, _ = _two_trips(OFF)
    cfg = dataclasses.replace(CFG, epochs=1)
    plain = make_reconstruction(poses, views, cfg, lidar)
    hooked = make_reconstruction(poses, views, cfg, lidar, trips=layout)  # the layout is ignored when off
    assert hooked.poses is None and hooked.fused and plain.fused  # off: the default (fused) step engine
    optimise(plain, progress=False)
    optimise(hooked, progress=False)
    for k, v in plain.model.state_dict().items():
        assert torch.equal(v, hooked.model.state_dict()[k]), k
    # off, the pose_* fields are not part of the cache key: reconstructions made before they existed stay valid
    assert ReconConfig().optimisation_dict() == dataclasses.replace(ReconConfig(), pose_lr_xy=1.0).optimisation_dict()
    assert not any(k.startswith("pose_") for k in ReconConfig().optimisation_dict())
    assert "pose_lr_xy" in ReconConfig(pose_correction=True).optimisation_dict()
    one = TripLayout(np.zeros(views.num_views, int), np.zeros((1, 2)), np.zeros(len(lidar), int))
    assert make_reconstruction(poses, views, dataclasses.replace(cfg, pose_correction=True), lidar,
                               trips=one).poses is None  # one trip: nothing to correct


def test_pose_correction_steps_on_the_torch_engine():
    # the hooks live in the torch engine's step: a corrected reconstruction runs it whatever recon.engine asks
    poses, views, lidar, layout, _ = _two_trips(OFF)
    on = dataclasses.replace(CFG, epochs=1, pose_correction=True, pose_start=0.0)
    assert on.engine.fused
    asked_fused = make_reconstruction(poses, views, on, lidar, trips=layout)
    torch_engine = make_reconstruction(poses, views, dataclasses.replace(on, engine=StepEngine(fused=False)), lidar,
                                       trips=layout)
    assert not asked_fused.fused and asked_fused.cull is None and asked_fused.graph is None
    optimise(asked_fused, progress=False)
    optimise(torch_engine, progress=False)
    np.testing.assert_array_equal(asked_fused.poses.values(), torch_engine.poses.values())
    assert np.abs(asked_fused.poses.values()[1]).max() > 0
    for k, v in asked_fused.model.state_dict().items():
        assert torch.equal(v, torch_engine.model.state_dict()[k]), k


def test_checkpoint_resume_keeps_the_corrections(tmp_path):
    poses, views, lidar, layout, _ = _two_trips(OFF)
    cfg = dataclasses.replace(CFG, epochs=1, pose_correction=True, pose_start=0.0, checkpoint_every=5)
    straight = make_reconstruction(poses, views, cfg, lidar, trips=layout)
    optimise(straight, progress=False)
    part = make_reconstruction(poses, views, cfg, lidar, trips=layout)
    optimise(part, tmp_path / "c.pt", stop_after=13, progress=False)
    resumed = make_reconstruction(poses, views, cfg, lidar, trips=layout)
    optimise(resumed, tmp_path / "c.pt", progress=False)
    np.testing.assert_array_equal(resumed.poses.values(), straight.poses.values())
    assert np.abs(straight.poses.values()[1]).max() > 0
    off = make_reconstruction(poses, views, dataclasses.replace(cfg, pose_correction=False), lidar)
    with pytest.raises(ValueError, match="c.pt"):
        optimise(off, tmp_path / "c.pt", progress=False)


def test_config_and_layout_errors():
    with pytest.raises(ValueError, match=r"recon\.pose_start"):
        ReconConfig(pose_start=1.0)
    with pytest.raises(ValueError, match=r"recon\.pose_lr_yaw"):
        ReconConfig(pose_lr_yaw=-1.0)
    with pytest.raises(ValueError, match=r"recon\.pose_register_resolution"):
        ReconConfig(pose_register_resolution=0.0)
    with pytest.raises(ValueError, match="view_trip"):
        TripLayout(np.array([0, 2]), np.zeros((2, 2)))
    poses, views, lidar, layout, _ = _two_trips(OFF)
    with pytest.raises(ValueError, match="lidar_trip"):
        make_reconstruction(poses, views, dataclasses.replace(CFG, pose_correction=True), lidar,
                            trips=dataclasses.replace(layout, lidar_trip=None))


def test_pipeline_stores_and_reuses_the_corrections(tmp_path):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["world=tiny", "recon=tiny", "+pose_error=strong", "recon.multi_trip=true",
                                           "recon.group_distance=40", "recon.pose_correction=true"])
    store = simulate_world(to_dataclass(cfg.world, WorldConfig), tmp_path, device="cpu", progress=False)
    rc, seg = to_dataclass(cfg.recon, ReconConfig), to_dataclass(cfg.segmenter, SegmenterConfig)
    group = stage.plan_groups(store, rc)[0]
    res = stage.reconstruct_group(store, group, rc, seg, tmp_path, progress=False)
    field = read_json(res.root / "field.json")
    values = np.asarray(field["pose_corrections"]["values"])
    assert values.shape == (2, 4) and np.all(values[0] == 0)
    residual = field["stats"]["pose_residual"]
    assert set(residual) == set(group.trips) and all({"before", "after"} <= set(r) for r in residual.values())
    assert residual[group.trips[1]]["before"][0] > 0.1  # strong error: decimetres between the trips
    # a new render setting re-renders from field.pt at the stored corrections: the same BEVs as the first render
    again = stage.reconstruct_group(store, group, dataclasses.replace(rc, bev_alpha_threshold=0.5 + 1e-9), seg,
                                    tmp_path, progress=False)
    assert again.render.name != res.render.name
    assert again.field.pose_corrections == res.field.pose_corrections
    for token in res.keyframes:
        np.testing.assert_array_equal(again.bev(token).classes, res.bev(token).classes)
