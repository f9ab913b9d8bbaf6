"""Lane centreline pseudo-labels: trajectory clustering, per-keyframe paths, store, evaluation, 4-class training."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from engine.recon.config import ReconConfig
from mapping.configs import register_configs, to_dataclass
from mapping.conventions import CENTERLINE_CLASS, ELEMENT_CLASS_NAMES, NUM_POINTS, pseudo_label_grid
from mapping.data.io import DataError, atomic_write_json, read_json
from mapping.data.records import MapElement, VectorMap
from mapping.data.simulate import simulate_world
from mapping.data.store import WorldStore
from mapping.data.synthetic import WorldConfig
from mapping.eval.chamfer_ap import ScoredElement, evaluate_chamfer_ap
from mapping.labels.centerline import (
    CenterlineConfig, CenterlineGraph, bev_instances, centerline_store_root, cluster_trajectories, corridor_mask,
    evaluate_centerlines, graph_from_polylines, group_graphs, gt_centerlines, keyframe_centerlines, make_centerlines,
)  # fmt: skip
from mapping.labels.post import PseudoLabel
from mapping.labels.store import LabelStore, write_label_store

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
CFG = CenterlineConfig()
register_configs()


def _line(a, b, step=0.5) -> np.ndarray:
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = int(np.ceil(np.linalg.norm(b - a) / step)) + 1
    return a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)


def _left_turn(start_x: float, radius: float = 10.0, straight: float = 20.0) -> np.ndarray:
    """East along y = 0 from x = 0 to start_x, then a 90 degree left arc, then north."""
    theta = np.linspace(0.0, np.pi / 2, 40)
    arc = np.c_[start_x + radius * np.sin(theta), radius * (1 - np.cos(theta))]
    north = _line(arc[-1], arc[-1] + [0.0, straight])
    return np.concatenate([_line([0.0, 0.0], [start_x, 0.0])[:-1], arc, north[1:]])


def _by_members(graph: CenterlineGraph) -> dict[tuple[int, ...], list[np.ndarray]]:
    out: dict[tuple[int, ...], list[np.ndarray]] = {}
    for line, members in zip(graph.lines, graph.trips):
        out.setdefault(members, []).append(line)
    return out


def _pose(x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    t = np.eye(4)
    t[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    t[:2, 3] = x, y
    return t


# ----------------------------------------------------------------------------- clustering


def test_one_lane_is_averaged_and_the_next_lane_stays_apart():
    a = _line([0, 0], [40, 0])
    b = _line([5, 0.4], [45, 0.4])  # same lane, 0.4 m off: misalignment + wander
    c = _line([0, 3.5], [40, 3.5])  # the next lane, same direction
    graph = cluster_trajectories([a, b, c], CFG)
    lines = _by_members(graph)
    assert sorted(lines) == [(0,), (0, 1), (1,), (2,)]
    (shared,) = lines[0, 1]
    # the average lies between the two trips, over their overlap (within one resampling step)
    assert np.abs(shared[1:-1, 1] - 0.2).max() < 1e-6
    assert abs(shared[0, 0] - 5.0) <= CFG.step and abs(shared[-1, 0] - 40.0) <= CFG.step
    (lane_c,) = lines[2,]
    assert np.allclose(lane_c[:, 1], 3.5) and lane_c[0, 0] < lane_c[-1, 0]
    # a joins b's lane (a merge: a's piece ends where the shared one starts), b leaves it alone
    index = {m: i for i, m in enumerate(graph.trips)}
    assert set(graph.edges) == {(index[0,], index[0, 1]), (index[0, 1], index[1,])}
    assert np.array_equal(lines[0,][0][-1], shared[0]) and np.array_equal(shared[-1], lines[1,][0][0])


def test_divergence_splits_where_the_branches_part():
    straight = _line([0, 0], [45, 0])
    turning = _left_turn(20.0)
    graph = cluster_trajectories([straight, turning], CFG)
    lines = _by_members(graph)
    assert sorted(lines) == [(0,), (0, 1), (1,)]
    (shared,), (ahead,), (left,) = lines[0, 1], lines[0,], lines[1,]
    # sharing is detected while the turn is within match_distance, and cut back to where the paths
    # part by split_tolerance: x = 20 + R sin(acos(1 - tol / R)) (+ up to two resampling steps)
    cut_x = 20.0 + 10.0 * np.sin(np.arccos(1.0 - CFG.split_tolerance / 10.0))
    assert cut_x <= shared[-1, 0] <= cut_x + 2 * CFG.step
    assert np.abs(shared[shared[:, 0] <= 19.0, 1]).max() < 1e-9  # the straight approach, averaged
    assert np.abs(shared[:, 1]).max() <= CFG.split_tolerance / 2  # half the turn's offset at the cut
    # both branches start at the shared line's end and run on: one east, one north
    assert np.array_equal(ahead[0], shared[-1]) and np.array_equal(left[0], shared[-1])
    assert ahead[-1, 0] == pytest.approx(45.0) and left[-1, 1] == pytest.approx(30.0)
    i_shared = graph.trips.index((0, 1))
    assert sorted(graph.edges) == sorted([(i_shared, graph.trips.index((0,))), (i_shared, graph.trips.index((1,)))])
    # path-wise instances in the BEV of an ego on the approach: two paths sharing the approach
    paths = bev_instances(graph, _pose(15.0, 0.0), "paths")
    assert len(paths) == 2 and all(np.array_equal(p[0], paths[0][0]) for p in paths)
    assert len(bev_instances(graph, _pose(15.0, 0.0), "pieces")) == 3


def test_merge_ends_the_branches_where_the_shared_line_starts():
    straight = _line([0, 0], [45, 0])[::-1]  # westbound
    joining = _left_turn(20.0)[::-1]  # from the north, turning right onto the westbound lane
    graph = cluster_trajectories([straight, joining], CFG)
    lines = _by_members(graph)
    assert sorted(lines) == [(0,), (0, 1), (1,)]
    (shared,) = lines[0, 1]
    assert np.array_equal(lines[0,][0][-1], shared[0]) and np.array_equal(lines[1,][0][-1], shared[0])
    assert shared[0, 0] > shared[-1, 0]  # driving direction kept: west
    paths = bev_instances(graph, _pose(15.0, 0.0, np.pi), "paths")
    assert len(paths) == 2 and all(np.array_equal(p[-1], paths[0][-1]) for p in paths)  # they end together


def test_opposite_directions_and_crossings_never_associate():
    east = _line([0, 0], [40, 0])
    west = _line([40, 0.3], [0, 0.3])  # closer than match_distance, opposite heading
    north = _line([20, -20], [20, 20])  # crosses both
    graph = cluster_trajectories([east, west, north], CFG)
    assert sorted(graph.trips) == [(0,), (1,), (2,)] and graph.edges == ()
    assert [len(p) for p in graph.lines] == [len(east), len(west), len(north)]


def test_flicker_shorter_than_min_run_is_absorbed():
    a = _line([0, 0], [40, 0])
    b = _line([0, 0.5], [40, 0.5])
    b[40:43, 1] += 1.2  # a 1 m swerve: b briefly leaves match_distance of a
    graph = cluster_trajectories([a, b], CFG)
    assert graph.trips == ((0, 1),) and graph.edges == ()


def test_graph_from_polylines_and_path_cropping():
    west = _line([-60, 0], [0, 0])
    east = _line([0, 0], [60, 0])
    north = _left_turn(0.0)[1:]  # starts at the origin
    north[0] = [0.0, 0.0]
    graph = graph_from_polylines([west, east, north, _line([0, -8], [50, -8])])
    assert sorted(graph.edges) == [(0, 1), (0, 2)]
    vmap = keyframe_centerlines(graph, _pose(), min_length=2.0)
    assert len(vmap.elements) == 3  # west+east, west+north, the separate line
    for e in vmap.elements:
        assert e.cls == CENTERLINE_CLASS and e.points.shape == (NUM_POINTS, 2)
        assert np.abs(e.points[:, 0]).max() <= 30.0 + 1e-9 and np.abs(e.points[:, 1]).max() <= 15.0 + 1e-9
        assert e.points[0, 0] < e.points[-1, 0] or e.points[-1, 1] > e.points[0, 1]  # driving direction
    # the path west + east runs the whole range; a heading of 90 degrees sees the same lanes across
    assert any(np.allclose(e.points[[0, -1], 0], [-30, 30]) for e in vmap.elements)
    turned = keyframe_centerlines(graph, _pose(yaw=np.pi / 2), min_length=2.0)
    assert all(np.abs(e.points[:, 1]).max() <= 15.0 + 1e-9 for e in turned.elements)
    with pytest.raises(ValueError, match="instances"):
        bev_instances(graph, _pose(), "lanes")


def test_corridor_mask_radius():
    grid = pseudo_label_grid()
    mask = corridor_mask([_line([-50, 0], [50, 0])], _pose(), radius=1.5, grid=grid)
    col = grid.xy_to_pixel(np.array([[0.0, 1.4], [0.0, 1.6], [0.0, -1.4], [0.0, -1.6]]))[:, 1].astype(int)
    assert mask[:, col[0]].all() and not mask[:, col[1]].any() and mask[:, col[2]].all() and not mask[:, col[3]].any()
    assert abs(mask.mean() - 3.0 / 30.0) < 0.01


def test_config_and_input_errors():
    with pytest.raises(ValueError, match="centerline.match_distance"):
        CenterlineConfig(match_distance=0.0)
    with pytest.raises(ValueError, match="centerline.instances"):
        CenterlineConfig(instances="lanes")
    with pytest.raises(ValueError, match=r"trajectories\[1\]"):
        cluster_trajectories([_line([0, 0], [9, 0]), np.zeros((4, 3))], CFG)
    empty = cluster_trajectories([np.zeros((5, 2)), _line([0, 0], [1, 0])], CFG)  # parked / shorter than min_length
    assert empty.lines == () and empty.edges == () and bev_instances(empty, _pose()) == []
    assert MapElement(CENTERLINE_CLASS, np.zeros((2, 2))).cls == 3
    with pytest.raises(ValueError, match="cls"):
        MapElement(len(ELEMENT_CLASS_NAMES), np.zeros((2, 2)))


def test_chamfer_ap_reports_the_centerline_class():
    line = _line([0, 0], [20, 0])
    gt = {"t": VectorMap((MapElement(0, line + [0, 2]), MapElement(CENTERLINE_CLASS, line)))}
    preds = {"t": [ScoredElement(CENTERLINE_CLASS, line + [0, 0.2], 0.9)]}
    res = evaluate_chamfer_ap(preds, gt)
    assert res.class_names == ELEMENT_CLASS_NAMES and res.class_ap[CENTERLINE_CLASS] == 1.0 and res.class_ap[0] == 0.0
    only = evaluate_chamfer_ap(preds, gt, class_names=("centerline",), class_ids=(CENTERLINE_CLASS,))
    assert only.mean_ap == 1.0 and only.num_gt == (1,)
    with pytest.raises(ValueError, match="class_ids"):
        evaluate_chamfer_ap(preds, gt, class_names=("centerline",), class_ids=(2, 3))
    plain = {"t": VectorMap((MapElement(0, line),))}
    assert evaluate_chamfer_ap({"t": []}, plain).class_names == ("divider", "ped_crossing", "boundary")


# ----------------------------------------------------------------------------- the stage on the tiny world


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["world=tiny", "world.trips.duration=2.0"])
    root = tmp_path_factory.mktemp("data")
    store = simulate_world(to_dataclass(cfg.world, WorldConfig), root, device="cpu", progress=False)
    return store, root


def test_store_on_the_tiny_world(tiny, monkeypatch, tmp_path):
    store, root = tiny
    recon = ReconConfig(multi_trip=True)
    import mapping.labels.centerline as centerline

    calls = []
    real = centerline.label_group
    monkeypatch.setattr(centerline, "label_group", lambda *a: (calls.append(1), real(*a))[1])
    labels = make_centerlines(store, recon, CFG, root)
    assert labels.root == centerline_store_root(store, recon, CFG, root) and labels.root.parent.name == store.root.name
    assert set(labels.tokens) == {s.token for s in store.samples()} and calls
    n = len(calls)
    assert make_centerlines(store, recon, CFG, root).root == labels.root and len(calls) == n  # complete: reused
    for token in labels.tokens:
        label = labels.read(token)
        assert label.vectors.elements and {e.cls for e in label.vectors.elements} == {CENTERLINE_CLASS}
        assert abs(label.mask.mean() - label.coverage) < 1e-9 and 0 < label.coverage < 0.2
    groups = group_graphs(labels)
    assert {g.location for g in groups} == {"loc00"} and sum(len(g.trips) for g in groups) == 2
    copy = LabelStore.open(shutil.copytree(labels.root, tmp_path / "copy"))
    marker = next((copy.root / "groups").glob("*.json"))
    bad = read_json(marker)
    del bad["graph"]
    atomic_write_json(marker, bad)
    with pytest.raises(DataError, match="graph"):
        group_graphs(copy)


def test_evaluation_on_the_tiny_world(tiny):
    store, root = tiny
    labels = make_centerlines(store, ReconConfig(multi_trip=True), CenterlineConfig(true_poses=True), root)
    gt = gt_centerlines(store, tokens=labels.tokens)
    assert set(gt) == set(labels.tokens) and all(e.cls == CENTERLINE_CLASS for v in gt.values() for e in v.elements)
    ev = evaluate_centerlines(labels, store, gt=gt)
    full, observed = ev["full"], ev["observed"]
    assert full.class_names == observed.class_names == ("centerline",)
    assert observed.num_gt[0] < full.num_gt[0] and full.num_pred == observed.num_pred
    # at the true poses every label is its own lane within the trip's wander: all true positives at 1 m
    # in the corridor, whose GT also holds the stubs of the branches not driven (so recall < 1)
    assert observed.ap[1, 0] >= full.ap[1, 0] and observed.ap[1, 0] > 0.2
    tp = np.sqrt(observed.ap[1, 0] * observed.num_pred[0] * observed.num_gt[0])
    assert tp == pytest.approx(observed.num_pred[0], rel=1e-6)
    # the ceiling: the GT paths inside the corridor, all of them true positives, but not every GT
    ceiling = ev["observed_ceiling"]
    tp = np.sqrt(ceiling.ap[:, 0] * ceiling.num_pred[0] * ceiling.num_gt[0])
    assert ceiling.num_pred[0] > 0 and np.allclose(tp, ceiling.num_pred[0]) and ceiling.num_gt == observed.num_gt


def test_script_writes_store_and_figure(tiny, tmp_path):
    store, root = tiny
    fig = tmp_path / "cl.png"
    cmd = [sys.executable, "scripts/make_centerlines.py", "world=tiny", "world.trips.duration=2.0",
           "recon.multi_trip=true", f"data_root={root}", f"hydra.run.dir={tmp_path}/hydra", "device=cpu",
           f"+figure={fig}"]  # fmt: skip
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "| multi-trip paths | observed |" in run.stdout and fig.stat().st_size > 10_000


# ----------------------------------------------------------------------------- 4-class training


@pytest.fixture(scope="module")
def fake_world(tmp_path_factory):
    from tests._train_fixtures import write_tiny_world  # noqa: PLC0415

    root = write_tiny_world(tmp_path_factory.mktemp("world"))
    for loc in ("loc0", "loc1"):  # lanes along the trips (x forward) and their opposite direction
        lines = [_line([-40, 0], [60, 0], 1.0).tolist(), _line([60, 3.5], [-40, 3.5], 1.0).tolist()]
        atomic_write_json(root / loc / "map.json", {"elements": [], "centerlines": lines})
    return root


def _model_cfg(num_classes: int):
    from mapping.model.config import ModelConfig  # noqa: PLC0415

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(None, overrides=["+model=tiny", "model.decoder.layers=1", f"model.num_classes={num_classes}"])
    return to_dataclass(cfg.model, ModelConfig)


def test_four_class_training_step(fake_world, tmp_path):
    from mapping.train.assign import AssignConfig  # noqa: PLC0415
    from mapping.train.config import AugmentConfig, DataConfig, TrainConfig  # noqa: PLC0415
    from mapping.train.assign import CostConfig  # noqa: PLC0415
    from mapping.train.dataset import collate  # noqa: PLC0415
    from mapping.train.run import build_trainer  # noqa: PLC0415

    data = DataConfig(centerlines=True, augment=AugmentConfig(enabled=False))
    assign = AssignConfig(mask_aware=False, cost=CostConfig(dice_weight=0.0))
    train = TrainConfig(batch_size=2, warmup_iters=0, lr=2e-3, eval_batch_size=2)
    with pytest.raises(ValueError, match="model.num_classes=4"):
        build_trainer(fake_world, data, train, _model_cfg(3), assign, device="cpu")
    trainer = build_trainer(fake_world, data, train, _model_cfg(4), assign, device="cpu", seed=1)
    item = trainer.train_set[0]
    assert (item["label_classes"] == CENTERLINE_CLASS).sum() == 2  # both lanes cross the whole range
    batch = collate([trainer.train_set[0], trainer.train_set[1]])
    first = trainer.train_step(batch).terms
    for _ in range(4):
        last = trainer.train_step(batch).terms
    assert np.isfinite(float(last["loss"])) and float(last["cls"]) < float(first["cls"])
    results = trainer.evaluate()
    assert results[0].class_names == ELEMENT_CLASS_NAMES and results[0].num_gt[CENTERLINE_CLASS] == 4  # 2 val keyframes
    # pseudo centrelines come from a centreline store, keyed by the same tokens
    with pytest.raises(ValueError, match="data.centerline_store"):
        DataConfig(targets="pseudo", label_store="x", centerlines=True)
    tokens = [f"trip0_kf{i}" for i in range(4)]
    mask = np.ones(pseudo_label_grid().shape, bool)
    pseudo = {t: PseudoLabel(VectorMap((MapElement(CENTERLINE_CLASS, _line([-20, 0.1], [25, 0.1], 5.0)),)), mask, 1.0)
              for t in tokens}  # fmt: skip
    made_from = WorldStore.open(fake_world).provenance  # stores given by folder must record their data
    cl_store = write_label_store(tmp_path / "cl", "h", pseudo, made_from.derived("centerlines"))
    map_store = write_label_store(tmp_path / "map", "h", {t: PseudoLabel(VectorMap(()), mask, 1.0) for t in tokens},
                                  made_from.derived("labels"))  # fmt: skip
    pdata = DataConfig(targets="pseudo", label_store=str(map_store.root), centerlines=True,
                       centerline_store=str(cl_store.root), augment=AugmentConfig(enabled=False))  # fmt: skip
    ptrainer = build_trainer(fake_world, pdata, train, _model_cfg(4), assign, device="cpu", seed=1)
    assert ptrainer.train_set[0]["label_classes"].tolist() == [CENTERLINE_CLASS]
    assert isinstance(LabelStore.open(cl_store.root), LabelStore)
    assert json.loads((cl_store.root / "index.json").read_text())["samples"].keys() == set(tokens)
