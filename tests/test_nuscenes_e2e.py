"""From a nuScenes-format download to pseudo-labels, MapTR info files and a trained model, through the
entry scripts with source=nuscenes, on the set exported from the tiny synthetic world; the labels
are compared with those the synthetic store gives for the same frames."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("nuscenes.nuscenes", reason="nuscenes-devkit extra not installed")

from hydra import compose, initialize_config_dir  # noqa: E402

from _nuscenes_fixtures import export_tiny  # noqa: E402
from engine.recon.config import ReconConfig  # noqa: E402
from mapping.configs import register_configs, to_dataclass  # noqa: E402
from mapping.data.nuscenes.adapter import NuScenesConfig  # noqa: E402
from mapping.data.nuscenes.store import NuScenesStore  # noqa: E402
from mapping.labels.api import make_labels  # noqa: E402
from mapping.labels.export_maptr import read_info_file  # noqa: E402
from mapping.labels.pipeline import make_pseudolabels  # noqa: E402
from mapping.labels.post import PostConfig  # noqa: E402
from mapping.labels.store import LabelStore  # noqa: E402
from mapping.run_config import RunConfig  # noqa: E402
from mapping.semantics.segmenters import SegmenterConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
register_configs()


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"_script_{name}", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def ex(tmp_path_factory):
    ex = export_tiny(tmp_path_factory.mktemp("nusc"))
    scenes = sorted(ex.manifest["scenes"])
    (ex.root / "geo_train.txt").write_text(f"{scenes[0]}\n")  # a user's split files: one scene each
    (ex.root / "geo_val.txt").write_text(f"{scenes[1]}\n")
    return ex


def _overrides(ex, data_root: Path) -> list[str]:
    """What a user passes for this dataset; the tiny set's 32 x 16 images are used as stored."""
    return [
        "source=nuscenes", f"nuscenes.dataroot={ex.root}", f"nuscenes.train_scenes={ex.root / 'geo_train.txt'}",
        f"nuscenes.val_scenes={ex.root / 'geo_val.txt'}", "segmenter=label_dir",
        f"segmenter.label_dir={ex.root / 'labels'}", "recon=tiny", "recon.image_width=0", "recon.crop_top=0.0", f"data_root={data_root}", "device=cpu",
    ]  # fmt: skip


def _compose(*overrides: str):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=list(overrides))


@pytest.fixture(scope="module")
def labelled(ex, tmp_path_factory):
    """mapping.labels.api.make_labels (what scripts/make_pseudolabels.py calls) with source=nuscenes:
    (report, data_root, hydra out dir)."""
    data_root, out = tmp_path_factory.mktemp("data"), tmp_path_factory.mktemp("run")
    report = make_labels(RunConfig.from_hydra(_compose(*_overrides(ex, data_root))), out)
    return report, data_root, out


def test_source_config_sets_the_reference_sizes():
    cfg = _compose("source=nuscenes", "nuscenes.version=v1.0-mini")
    assert cfg.source.kind == "nuscenes" and cfg.nuscenes.version == "v1.0-mini"
    assert (cfg.recon.image_width, cfg.recon.crop_top, cfg.data.image_scale) == (800, 0.5, 0.5)
    plain = _compose()
    assert plain.source.kind == "synthetic" and "nuscenes" not in plain and plain.recon.image_width == 0


def test_pseudolabels_match_the_synthetic_store(ex, labelled):
    report, data_root, out = labelled
    assert report is not None and json.loads((out / "label_eval.json").read_text())["store"] == report.store
    store = NuScenesStore.open(to_dataclass(_compose(*_overrides(ex, data_root)).nuscenes, NuScenesConfig), data_root)
    labels = LabelStore.open(report.store)
    assert Path(report.store).parent.name == store.name  # caches are keyed by the nuScenes store
    assert set(labels.tokens) == {s.token for s in store.samples()}  # sample tokens, both splits
    assert {k.split for k in report.keyframes.values()} == {"train", "val"}
    # the same frames through the synthetic store, with the renderer's exact labels (what label_dir reads here)
    seg = _compose("recon=tiny", "segmenter=exact")
    recon, post = to_dataclass(seg.recon, ReconConfig), to_dataclass(seg.post, PostConfig)
    exact = to_dataclass(seg.segmenter, SegmenterConfig)
    syn = make_pseudolabels(ex.store, recon, exact, post, data_root, progress=False)
    for token in labels.tokens:
        a, b = labels.read(token), syn.read(ex.manifest["samples"][token])
        # Only the LiDAR z targets differ: the ground rule's returns instead of the simulator's flag (and
        # poses through quaternions, ~1e-15): measured coverage within 2.3e-4, masks differing in <= 0.1 % of cells.
        assert abs(a.coverage - b.coverage) < 0.005 and (a.mask != b.mask).mean() < 0.01, token
        assert 0.05 < a.coverage < 0.5
    ap = report.ap["all"].observed["mAP"]
    assert 0.0 < ap <= 1.0  # scored against the map expansion's GT


def test_export_maptr_with_the_store_tokens(ex, labelled, tmp_path):
    report, data_root, _ = labelled
    cfg = _compose(*_overrides(ex, data_root), "+maptr=default", "maptr.label_store=auto", f"maptr.out_dir={tmp_path}",
                   "maptr.min_coverage=0.0")  # fmt: skip
    _script("export_maptr").main.__wrapped__(cfg)
    train, meta = read_info_file(tmp_path / "nuscenes_map_infos_temporal_train.pkl")
    labels = LabelStore.open(report.store)
    assert meta["pseudo_labels"]["store"] == report.store and meta["pseudo_labels"]["unlabelled"] == 0
    assert len(train) == 2 and all(i["token"] in labels for i in train)  # geo_train.txt's scene, every keyframe
    for info in train:
        assert (tmp_path / info["pseudo_mask_path"]).is_file()
        assert info["pseudo_coverage"] == pytest.approx(labels.coverage[info["token"]])
    val, _ = read_info_file(tmp_path / "nuscenes_map_infos_temporal_val.pkl")
    assert len(val) == 2 and all("annotation" in i for i in val)


@pytest.fixture(scope="module")
def trained(ex, labelled):
    """scripts/train.py +exp=singletrip with source=nuscenes (2 steps): (process, data_root)."""
    _, data_root, _ = labelled
    cmd = [sys.executable, "scripts/train.py", "+exp=singletrip", *_overrides(ex, data_root),
           f"hydra.run.dir={data_root}/hydra", "data.image_scale=1.0", "data.min_coverage=0.0", "train.batch_size=1",
           "train.epochs=1"]  # fmt: skip
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300), data_root


def test_train_script_on_nuscenes(labelled, trained):
    """+exp=singletrip with source=nuscenes: reuses the labels, trains 2 steps, scores the val scene."""
    report = labelled[0]
    run, data_root = trained
    assert run.returncode == 0, run.stderr[-3000:]
    log = run.stderr + run.stdout
    assert f"pseudo-labels (single-trip): reusing the complete store {report.store}" in log
    out = json.loads((data_root / "runs" / "singletrip" / "report.json").read_text())
    assert out["steps"] == 2 and out["config"]["source"]["kind"] == "nuscenes"  # geo_train.txt: 2 keyframes
    assert out["config"]["resolved"]["label_store"] == report.store
    assert [r["mode"] for r in out["evals"][-1]["results"]] == ["full", "observed"]  # val labelled: observed AP
    assert np.isfinite(out["evals"][-1]["results"][0]["mAP"])
    assert f"checkpoints  {data_root}/runs/singletrip/checkpoints/last.pt" in run.stdout  # the summary's paths


def test_predict_script_on_nuscenes(ex, trained, tmp_path):
    """scripts/predict.py on the run's checkpoint: the run's own data, labels and masks; files the evaluator
    and MapTR read; the same AP as the run's final evaluation."""
    from mapping.eval.io import load_predictions
    from mapping.labels.export_maptr import maptr_from_ego_pose
    from mapping.train.dataset import keyframes

    run, data_root = trained
    assert run.returncode == 0, run.stderr[-3000:]
    ckpt = data_root / "runs" / "singletrip" / "checkpoints" / "last.pt"
    out = tmp_path / "pred"
    assert _script("predict").main(["--checkpoint", str(ckpt), "--out", str(out), "--figures", "2"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [  # the evaluator's JSON inputs record their data beside them
        "eval.json", "eval.md", "figures", "gt.json", "gt.json.provenance.json", "masks.npz", "nuscmap_results.json",
        "predictions.json", "predictions.json.provenance.json",
    ]  # fmt: skip
    assert len(list((out / "figures").glob("*.png"))) == 2
    scored = json.loads((out / "eval.json").read_text())
    final = json.loads((data_root / "runs" / "singletrip" / "report.json").read_text())["evals"][-1]["results"]
    assert [scored[r["mode"]]["mAP"] for r in final] == [r["mAP"] for r in final]  # same model, samples, masks
    preds = load_predictions(out / "predictions.json")
    store = NuScenesStore.open(to_dataclass(_compose(*_overrides(ex, data_root)).nuscenes, NuScenesConfig), data_root)
    val = {k.sample.token: k for k in keyframes(store, "val")}
    assert set(preds) == set(val) and all(len(p) == 50 for p in preds.values())  # train.eval_max_predictions
    maptr = json.loads((out / "nuscmap_results.json").read_text())
    assert {r["sample_token"] for r in maptr["results"]} == set(val) and maptr["meta"]["use_camera"]
    for r in maptr["results"]:
        k = val[r["sample_token"]]
        assert k.lidar_to_ego is not None  # nuScenes: the sample's own LIDAR_TOP calibration
        m = maptr_from_ego_pose(k.sample.ego_to_world, k.lidar_to_ego)
        for v, p in zip(r["vectors"], preds[r["sample_token"]]):
            np.testing.assert_allclose(v["pts"], p.points @ m[:2, :2].T + m[:2, 2], atol=1e-9)
            assert (v["type"], v["pts_num"], v["confidence_level"]) == (p.cls, len(p.points), p.score)
    rescored = _script("evaluate").main(["--pred", str(out / "predictions.json"), "--gt", str(out / "gt.json"),
                                         "--masks", str(out / "masks.npz"), "--out", str(tmp_path / "again")])  # fmt: skip
    assert rescored == 0 and json.loads((tmp_path / "again.json").read_text()) == scored
