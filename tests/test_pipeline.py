"""Pseudo-label generation end to end on the tiny world: sharding, resume, index, evaluation."""

from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from engine.recon.config import ReconConfig
from mapping.configs import register_configs, to_dataclass
from mapping.data.simulate import simulate_world
from mapping.data.synthetic import WorldConfig
from mapping.labels.pipeline import LabelsConfig, evaluate_label_store, label_store_root, make_pseudolabels
from mapping.labels.post import PostConfig
from mapping.labels.store import LabelStore
from mapping.semantics.segmenters import SegmenterConfig

CONF = str(Path(__file__).resolve().parents[1] / "conf")
register_configs()


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["world=tiny", "recon=tiny"])
    root = tmp_path_factory.mktemp("data")
    store = simulate_world(to_dataclass(cfg.world, WorldConfig), root, device="cpu", progress=False)
    return (store, to_dataclass(cfg.recon, ReconConfig), to_dataclass(cfg.segmenter, SegmenterConfig),
            to_dataclass(cfg.post, PostConfig), root)  # fmt: skip


def test_shards_fill_one_store_and_resume(setup, monkeypatch):
    store, recon, seg, post, root = setup
    import mapping.labels.pipeline as pipeline

    calls = []
    real = pipeline._marker  # made once per group whose labels this process writes
    monkeypatch.setattr(pipeline, "_marker", lambda *a: (calls.append(a[0].name), real(*a))[1])
    first = make_pseudolabels(store, recon, seg, post, root, LabelsConfig(0, 2), progress=False)
    assert first is None and len(calls) == 1  # one of the two trips; the other shard is missing
    out = label_store_root(store, recon, seg, post, root)
    assert not (out / "index.json").exists()
    labels = make_pseudolabels(store, recon, seg, post, root, LabelsConfig(1, 2), progress=False)
    assert isinstance(labels, LabelStore) and len(calls) == 2 and calls[0] != calls[1]
    keyframes = {s.token for s in store.samples()}
    assert set(labels.tokens) == keyframes
    again = make_pseudolabels(store, recon, seg, post, root, LabelsConfig(0, 1), progress=False)
    assert again.root == labels.root and len(calls) == 2  # complete store reused, nothing redone
    for t in labels.tokens:
        label = labels.read(t)
        assert label.mask.shape == (1200, 600) and 0.0 < label.coverage < 1.0
        assert abs(label.mask.mean() - label.coverage) < 1e-6


def test_store_is_scored_against_gt(setup):
    store, recon, seg, post, root = setup
    labels = make_pseudolabels(store, recon, seg, post, root, progress=False)
    ev = evaluate_label_store(labels, store)
    assert set(ev["coverage"]) == set(labels.tokens)
    full, observed = ev["full"], ev["observed"]
    assert 0.0 <= full.mean_ap <= 1.0 and 0.0 <= observed.mean_ap <= 1.0
    assert full.to_dict()["mode"] == "full" and observed.to_dict()["mode"] == "observed"
    # GT restricted to the labels' observed area: fewer (or cut) GT elements than the full range
    assert sum(observed.to_dict()["num_gt"].values()) != sum(full.to_dict()["num_gt"].values())
    assert np.isfinite(list(ev["coverage"].values())).all()


def test_shard_config_validated():
    with pytest.raises(ValueError, match="labels.shard"):
        LabelsConfig(shard=2, num_shards=2)
    with pytest.raises(ValueError, match="labels.post_workers"):
        LabelsConfig(post_workers=-1)


def test_overlapped_stages_write_the_same_store(setup, tmp_path):
    """Groups in flight, BEV writer threads and post-processing processes: the same labels as one at a time."""
    store, recon, seg, post, root = setup
    ref = make_pseudolabels(store, recon, seg, post, root, progress=False)
    lab = make_pseudolabels(store, recon, seg, post, tmp_path, LabelsConfig(concurrent_groups=2, post_workers=2,
                                                                           io_workers=2), progress=False)
    assert lab.root.name == ref.root.name and set(lab.tokens) == set(ref.tokens)
    for t in ref.tokens:
        assert (lab.root / f"{t}.npz").read_bytes() == (ref.root / f"{t}.npz").read_bytes(), t
    import mapping.labels.pipeline as pipeline

    markers = pipeline.group_markers(lab)
    assert [m.field_stats.optimise.concurrent for m in markers] == [2, 2]
    assert {t: c for m in markers for t, c in m.coverage.items()} == ref.coverage == lab.coverage
    assert all(m.post_cpu_seconds and set(m.post_cpu_seconds) == set(m.coverage) for m in markers)


def test_joblib_multirun_over_shards(tmp_path):
    """The documented parallel path: a Hydra multirun over labels.shard with the joblib launcher."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "scripts/make_pseudolabels.py", "-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
           "world=tiny", "recon=tiny", "labels.num_shards=2", "labels.shard=0,1", f"data_root={tmp_path}",
           f"hydra.sweep.dir={tmp_path / 'multirun'}"]  # fmt: skip
    run = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    stores = list((tmp_path / "labels").glob("*/single_trip-*/index.json"))
    assert len(stores) == 1
    labels = LabelStore.open(stores[0].parent)
    from mapping.data.store import WorldStore

    (world,) = [p for p in (tmp_path / "worlds").iterdir() if p.is_dir()]  # not the build lock
    assert set(labels.tokens) == {s.token for s in WorldStore.open(world).samples()}  # both jobs' groups
    assert "label store" in run.stdout  # the job that finished the store scored it
