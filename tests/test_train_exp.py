"""The training experiments (conf/exp): composition, the method switches, pseudo-labels built by the pipeline.

Every experiment file composes into valid typed configs; the Tab. 3 ablation rows form a
chain that switches one component on per row; data.label_store=auto builds the label
store through mapping.labels.pipeline (sharded over DDP ranks) and reuses it; and
scripts/train.py +exp=multitrip runs end to end on the tiny world.
"""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from engine.recon.config import ReconConfig
from mapping.configs import register_configs, to_dataclass
from mapping.data.io import DataError
from mapping.data.simulate import simulate_world
from mapping.data.synthetic import WorldConfig
from mapping.labels.pipeline import label_store_root
from mapping.labels.post import PostConfig
from mapping.model.config import ModelConfig
from mapping.semantics.segmenters import SegmenterConfig
from mapping.train import ddp
from mapping.train.assign import AssignConfig
from mapping.train.config import DataConfig, LossConfig, TrainConfig
from mapping.train.losses import MapCriterion
from mapping.train.losses_raster import rendered_dice_loss
from mapping.train.assign.matching import Matching
from mapping.train.run import pseudo_label_store
from tests.test_train_losses import MAP_ONLY, _batch, _outputs, _result

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
EXPERIMENTS = sorted(str(p.relative_to(CONF / "exp").with_suffix("")) for p in (CONF / "exp").rglob("*.yaml"))
TINY = ["world=tiny", "world.locations.count=2", "world.locations.val_count=1", "recon=tiny", "recon.epochs=2"]


@functools.lru_cache(maxsize=None)
def _compose(*overrides: str):
    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=["data_root=/data", *overrides])
    OmegaConf.resolve(cfg)
    return cfg


def _flat(cfg) -> dict:
    """Dotted key -> value of the groups a training run reads."""
    out = {}

    def walk(node, prefix):
        for k, v in node.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            else:
                out[f"{prefix}{k}"] = v

    walk({k: OmegaConf.to_container(cfg[k]) for k in ("data", "train", "assign", "recon", "model", "post")}, "")
    return out


# ---------------------------------------------------------------- composition and switches


@pytest.mark.parametrize("exp", EXPERIMENTS)
def test_every_experiment_composes_into_valid_configs(exp):
    cfg = _compose(f"+exp={exp}")
    data, train = to_dataclass(cfg.data, DataConfig), to_dataclass(cfg.train, TrainConfig)
    to_dataclass(cfg.assign, AssignConfig), to_dataclass(cfg.model, ModelConfig)
    recon, post = to_dataclass(cfg.recon, ReconConfig), to_dataclass(cfg.post, PostConfig)
    assert isinstance(recon, ReconConfig) and isinstance(post, PostConfig)
    assert train.log_dir == f"/data/runs/{train.name}"
    if data.targets == "pseudo":  # every pseudo-label experiment builds its labels with the pipeline
        assert data.label_store == "auto"


MASK_AWARE = {"assign.mask_aware": True, "train.loss.dice_masked": True, "train.loss.bev_masked": True,
              "train.loss.cls_exclude_masked": True}  # fmt: skip
MAPVR = {"train.loss.dice_weight": 15.0, "train.loss.dir_mode": "self", "train.loss.dir_weight": 0.002,
         "assign.cost.dice_weight": 10.0}  # fmt: skip
PV_SEG = {"data.pv_targets": "labels", "data.pv_labels": "segmenter", "train.loss.pv_weight": 10.0}
NAIVE = {"assign.mask_aware": False, "assign.cost.dice_weight": 0.0, "train.loss.dice_weight": 0.0,
         "train.loss.bev_masked": False, "train.loss.cls_exclude_masked": False, "data.pv_targets": "projected",
         "train.loss.dir_mode": "target"}  # fmt: skip


@pytest.mark.parametrize(
    "exp,expected",
    [
        ("singletrip", {**MASK_AWARE, **MAPVR, **PV_SEG, "data.min_coverage": 0.3, "recon.multi_trip": False}),
        ("multitrip", {**MASK_AWARE, **MAPVR, **PV_SEG, "data.min_coverage": 0.5, "recon.multi_trip": True}),
        ("naive_single", {**NAIVE, "data.min_coverage": 0.5, "recon.multi_trip": False}),
        ("naive_multi", {**NAIVE, "data.min_coverage": 0.5, "recon.multi_trip": True}),
        ("ablation/r2_tau30", {**NAIVE, "data.min_coverage": 0.3}),
        ("ablation/r3_render_dir", {**MAPVR, "train.loss.dice_masked": False, "assign.mask_aware": False}),
    ],
)  # fmt: skip
def test_method_switches_land(exp, expected):
    flat = _flat(_compose(f"+exp={exp}"))
    assert {k: flat[k] for k in expected} == expected
    assert flat["data.targets"] == "pseudo" and flat["data.label_store"] == "auto"


def _diff(a: str, b: str) -> set[str]:
    fa, fb = _flat(_compose(f"+exp={a}")), _flat(_compose(f"+exp={b}"))
    return {k for k in fa.keys() | fb.keys() if fa.get(k) != fb.get(k)} - {"train.name", "train.log_dir"}


def test_ablation_rows_switch_one_component_each():
    """Tab. 3: every row is the previous one plus one component; the ends are the Tab. 2 runs."""
    assert _diff("ablation/r1_baseline", "naive_single") == set()
    assert _compose("+exp=ablation/r1_baseline").train.name == "naive_single"  # one run folder for both
    assert _diff("ablation/r1_baseline", "ablation/r2_tau30") == {"data.min_coverage"}
    assert _diff("ablation/r2_tau30", "ablation/r3_render_dir") == set(MAPVR) | {"train.loss.dice_masked"}
    assert _diff("ablation/r3_render_dir", "ablation/r4_pv_seg") == set(PV_SEG)
    assert _diff("ablation/r4_pv_seg", "ablation/r5_mask_aware") == set(MASK_AWARE)
    assert _diff("ablation/r5_mask_aware", "singletrip") == set()
    assert _diff("singletrip", "multitrip") == {"data.min_coverage", "recon.multi_trip"}
    assert _diff("naive_single", "naive_multi") == {"recon.multi_trip"}


def test_method_composes_over_the_cpu_training_settings():
    """+exp=[demo,multitrip]: the demo's CPU training settings, multitrip's method and labels."""
    flat, demo = _flat(_compose("+exp=[demo,multitrip]", "recon=cpu")), _flat(_compose("+exp=demo"))
    assert flat["train.batch_size"] == demo["train.batch_size"] == 1 and flat["model.decoder.layers"] == 2
    assert flat["recon.spacing"] == 0.1 and flat["recon.multi_trip"] is True and flat["train.name"] == "multitrip"
    assert {k: flat[k] for k in MASK_AWARE} == MASK_AWARE and {k: flat[k] for k in MAPVR} == MAPVR


def test_dice_masked_switch_changes_the_loss():
    """dice_masked=False scores the Dice over every cell: the labels' unobserved cells count as empty."""
    # the label is the observed (front, u > 0.5) part of a line the prediction continues into the unobserved half
    label = torch.tensor([[[0.6, 0.5], [0.75, 0.5], [0.9, 0.5]]])
    pred = torch.tensor([[[0.1, 0.5], [0.5, 0.5], [0.9, 0.5]]])
    outputs = _outputs(pred[None, None], torch.zeros(1, 1, 1, 3))
    mask = torch.zeros(1, 16, 8, dtype=torch.bool)
    mask[:, :8] = True  # rows 0-7: the front half (u > 0.5)
    batch = _batch(torch.tensor([[0]]), label[None], mask)
    match = [[Matching(_result([0]), np.zeros(1, bool))]]
    terms = {}
    for masked in (True, False):
        cfg = LossConfig(**MAP_ONLY, dir_weight=0.0, dice_weight=1.0, dice_shape=(16, 8), dice_masked=masked)
        terms[masked] = float(MapCriterion(cfg)(outputs, batch, match).terms["dice"])
    poly = torch.tensor([False])
    want_masked = rendered_dice_loss(pred, label, poly, [(0,)], mask[0].float(), (16, 8))
    want_all = rendered_dice_loss(pred, label, poly, [(0,)], torch.ones(16, 8), (16, 8))
    assert terms[True] == pytest.approx(float(want_masked.sum()), rel=1e-5)
    assert terms[False] == pytest.approx(float(want_all.sum()), rel=1e-5)
    assert terms[False] > terms[True] + 0.1  # unmasked, the prediction's unobserved half is a false positive


# ---------------------------------------------------------------- data.label_store resolution


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny world of one location with two trips: two single-trip groups."""
    cfg = _compose(*[o for o in TINY if not o.startswith("world.locations")])
    root = tmp_path_factory.mktemp("data")
    store = simulate_world(to_dataclass(cfg.world, WorldConfig), root, device="cpu", progress=False)
    configs = (to_dataclass(cfg.recon, ReconConfig), to_dataclass(cfg.segmenter, SegmenterConfig),
               to_dataclass(cfg.post, PostConfig))  # fmt: skip
    return store, configs, root


def test_label_store_errors_name_the_field(tiny, tmp_path):
    store, (recon, seg, post), root = tiny
    with pytest.raises(DataError, match=r"data.label_store='.*nowhere'.*label_store=auto"):
        pseudo_label_store(store, DataConfig(targets="pseudo", label_store=str(tmp_path / "nowhere")), recon, seg,
                           post, root)  # fmt: skip
    auto = DataConfig(targets="pseudo", label_store="auto")
    with pytest.raises(ValueError, match=r"data.label_store=auto .* needs the recon / post"):
        pseudo_label_store(store, auto, None, seg, None, root)
    with pytest.raises(ValueError, match=r"recon.splits \['val'\] must include data.train_split 'train'"):
        pseudo_label_store(store, auto, ReconConfig(splits=("val",)), seg, post, root)
    with pytest.raises(ValueError, match="data.label_store must name"):
        DataConfig(targets="pseudo", label_store=None)


def test_ranks_share_label_generation_and_wait_for_each_other(tiny, monkeypatch):
    """Two ranks: each labels its shard of the groups once; the first to finish polls until the store is done."""
    store, (recon, seg, post), root = tiny
    import mapping.labels.pipeline as pipeline

    calls = []
    real = pipeline._post_job  # once per group this process labels (its reconstruction's result -> labels)
    monkeypatch.setattr(pipeline, "_post_job", lambda *a: (calls.append(a[1].group), real(*a))[1])
    data = DataConfig(targets="pseudo", label_store="auto")
    other: list = []

    def rank0_runs_while_rank1_waits(seconds: float) -> None:
        if not other:  # rank 0 labels its groups (and, finishing last, writes the index)
            other.append(pseudo_label_store(store, data, recon, seg, post, root, ddp.DistContext(0, 2, 0)))

    rank1 = pseudo_label_store(store, data, recon, seg, post, root, ddp.DistContext(1, 2, 1), poll_s=0.0,
                               sleep=rank0_runs_while_rank1_waits)  # fmt: skip
    groups = {s.trip for s in store.samples()}  # single-trip: one group per trip
    assert sorted(calls) == sorted(groups) and len(calls) == 2  # every group exactly once over both ranks
    assert rank1.root == other[0].root == label_store_root(store, recon, seg, post, root)
    assert set(rank1.tokens) == {s.token for s in store.samples()}
    again = pseudo_label_store(store, data, recon, seg, post, root)
    assert again.root == rank1.root and len(calls) == 2  # complete: reused, nothing relabelled


# ---------------------------------------------------------------- scripts/train.py end to end


def _train(data_root: Path, *overrides: str) -> subprocess.CompletedProcess:
    cmd = [
        sys.executable, "scripts/train.py", "+exp=multitrip", *TINY, f"data_root={data_root}",
        f"hydra.run.dir={data_root}/hydra", "device=cpu", "train.batch_size=2", "train.epochs=1",
        # the tiny world's 32 x 16 px views see ~13 % of the BEV range: keep every sample
        "data.min_coverage=0.0", *overrides,
    ]  # fmt: skip
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_train_script_multitrip_builds_then_reuses_labels(tmp_path):
    run = _train(tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    log = run.stderr + run.stdout
    assert "pseudo-labels (multi-trip): building" in log and "reusing" not in log
    stores = list((tmp_path / "labels").glob("*/multi_trip-*/index.json"))
    assert len(stores) == 1
    store = stores[0].parent
    files = sorted(store.rglob("*")) + sorted((tmp_path / "recon").rglob("*.json"))
    mtimes = {p: p.stat().st_mtime_ns for p in files}
    report = json.loads((tmp_path / "runs" / "multitrip" / "report.json").read_text())
    assert report["steps"] == 2 and report["config"]["resolved"]["label_store"] == str(store)
    assert report["config"]["assign"]["mask_aware"] is True and report["config"]["recon"]["multi_trip"] is True
    modes = [r["mode"] for r in report["evals"][-1]["results"]]
    assert modes == ["full", "observed"]  # the store labels the val split too: observed-area AP
    assert "| observed |" in run.stdout and (tmp_path / "runs" / "multitrip" / "report.md").is_file()

    again = _train(tmp_path, "train.name=again", "train.max_steps=1")
    assert again.returncode == 0, again.stderr[-3000:]
    log = again.stderr + again.stdout
    assert f"pseudo-labels (multi-trip): reusing the complete store {store}" in log and "building" not in log
    assert {p: p.stat().st_mtime_ns for p in files} == mtimes  # no label or reconstruction file rewritten
    assert sorted(store.rglob("*")) + sorted((tmp_path / "recon").rglob("*.json")) == files
    assert json.loads((tmp_path / "runs" / "again" / "report.json").read_text())["steps"] == 1
