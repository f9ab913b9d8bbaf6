"""Pieces of scripts/predict.py and of the figures it draws: checkpoint reading, MapTR's frame and
results file, the qualitative figure. End to end: tests/test_train_e2e.py (synthetic) and
tests/test_nuscenes_e2e.py (nuScenes, with pseudo-labels and masks)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from mapping.conventions import BEV
from mapping.data.io import DataError
from mapping.data.records import MapElement, VectorMap
from mapping.eval.chamfer_ap import ScoredElement
from mapping.geometry import BevMask
from mapping.labels.export_maptr import maptr_from_ego_pose, maptr_results
from mapping.train.inference import PredictConfig, read_checkpoint, run_config
from mapping.viz.predictions import QualitativeSample, confident, mask_background, pick_tokens, qualitative_figure


def test_read_checkpoint_names_the_file_and_what_is_wrong(tmp_path):
    with pytest.raises(DataError, match=f"no checkpoint file at {tmp_path / 'none.pt'}"):
        read_checkpoint(tmp_path / "none.pt")
    torch.save({"weights": 1}, tmp_path / "bare.pt")
    with pytest.raises(DataError, match="bare.pt: not a training checkpoint"):
        read_checkpoint(tmp_path / "bare.pt")
    torch.save({"model": {"w": torch.zeros(1)}, "config": {}}, tmp_path / "noconfig.pt")
    with pytest.raises(DataError, match="noconfig.pt: the checkpoint holds no run config"):
        read_checkpoint(tmp_path / "noconfig.pt")

    class Payload:  # a pickle that would run code when unpickled without weights_only
        def __reduce__(self):
            return (print, ("unpickled",))

    (tmp_path / "crafted.pt").write_bytes(pickle.dumps({"model": Payload()}, protocol=2))
    with pytest.raises(DataError, match="crafted.pt: refused, it names a type or function outside"):
        read_checkpoint(tmp_path / "crafted.pt")
    good = {"model": {"w": torch.ones(2)}, "config": {"model": {}, "data": {}, "data_root": "d"}}
    torch.save(good, tmp_path / "good.pt")
    state, config = read_checkpoint(tmp_path / "good.pt")
    assert torch.equal(state["w"], torch.ones(2)) and config["data_root"] == "d"


def test_run_config_overrides():
    cfg = run_config({"data_root": "data", "nuscenes": {"dataroot": "/a"}}, ("data_root=/b", "nuscenes.dataroot=/c"))
    assert cfg.data_root == "/b" and cfg.nuscenes.dataroot == "/c"
    with pytest.raises(ValueError, match="key=value"):
        run_config({}, ("data_root",))
    with pytest.raises(ValueError, match="min_score"):
        PredictConfig(checkpoint="c", min_score=2.0)


def test_maptr_frame_of_a_synthetic_sample():
    # no LiDAR calibration: nuScenes' LIDAR_TOP mounting at the ego origin, x right and y forward
    pose = np.eye(4)
    pose[:3, 3] = (100.0, 50.0, 0.3)
    m = maptr_from_ego_pose(pose, None)
    ego = np.array([[10.0, 0.0], [0.0, 5.0]])  # 10 m ahead, 5 m left
    np.testing.assert_allclose(ego @ m[:2, :2].T + m[:2, 2], [[0.0, 10.0], [-5.0, 0.0]], atol=1e-12)
    lidar = np.eye(4)
    lidar[:3, :3] = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    lidar[:3, 3] = (1.0, 0.0, 1.8)  # mounted 1 m ahead of the ego origin: the map frame starts there
    m = maptr_from_ego_pose(pose, lidar)
    np.testing.assert_allclose(ego @ m[:2, :2].T + m[:2, 2], [[0.0, 9.0], [-5.0, -1.0]], atol=1e-12)


def test_maptr_results_file():
    preds = {"t": (ScoredElement(1, np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 0.0]]), 0.7),)}
    out = maptr_results(preds, {"t": maptr_from_ego_pose(np.eye(4), None)})
    (vec,) = out["results"][0]["vectors"]
    assert out["results"][0]["sample_token"] == "t" and set(out["meta"]) >= {"use_camera", "use_lidar"}
    assert (vec["type"], vec["cls_name"], vec["pts_num"], vec["confidence_level"]) == (1, "ped_crossing", 4, 0.7)
    np.testing.assert_allclose(vec["pts"], [[0.0, 0.0], [0.0, 2.0], [-1.0, 2.0], [0.0, 0.0]], atol=1e-12)


def _pred(score, y=0.0):
    return ScoredElement(0, np.array([[-10.0, y], [10.0, y]]), score)


def test_confident_and_pick_tokens():
    shown = confident((_pred(0.2), _pred(0.9, 1.0), _pred(0.5, 2.0)), 0.4)
    assert [e.points[0, 1] for e in shown.elements] == [1.0, 2.0]  # score order, below 0.4 left out
    assert pick_tokens(["c", "a", "b", "d", "e"], 3) == ["a", "c", "e"] and pick_tokens(["b", "a"], 5) == ["a", "b"]
    assert pick_tokens(["a"], 0) == []


def test_qualitative_figure_panels():
    mask = np.zeros(BEV.shape, bool)
    mask[:, : BEV.shape[1] // 2] = True  # the left half observed
    bm = BevMask(mask, BEV)
    bg = mask_background(bm)
    assert bg.shape == (*BEV.shape, 3) and (bg[0, 0] != bg[0, -1]).any()
    gt = VectorMap((MapElement(0, np.array([[-10.0, 2.0], [10.0, 2.0]])),))
    label = VectorMap((MapElement(0, np.array([[-5.0, 2.0], [5.0, 2.1]])),))
    samples = [QualitativeSample("a", gt, (_pred(0.9, 2.0), _pred(0.1)), label, bm),
               QualitativeSample("b", gt, (_pred(0.3),))]  # fmt: skip
    fig = qualitative_figure(samples, min_score=0.4)
    titles = [ax.get_title() for ax in fig.axes]
    assert len(fig.axes) == 6 and titles[0].startswith("a\nGT, observed 50 %")
    assert titles[1] == "pseudo-label (1) over GT" and titles[2].startswith("prediction: 1 of 2 with score >= 0.4")
    assert titles[4] == "no pseudo-label" and titles[5].startswith("prediction: 0 of 1")
    # the prediction panel: the GT underneath in grey, then the one confident prediction in its class colour
    lines = fig.axes[2].get_lines()
    assert len(lines) == 2 and lines[0].get_color() == "0.55"
    import matplotlib.pyplot as plt

    plt.close(fig)
    with pytest.raises(ValueError, match="at least one sample"):
        qualitative_figure([])
