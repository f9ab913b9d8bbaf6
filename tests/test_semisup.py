"""Semi-supervised training: GT subsets by trip, init_from weights, pre-training orchestration, +exp=semisup."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf
from omegaconf.errors import ConfigKeyError

from mapping.configs import register_configs, to_dataclass
from mapping.model.config import ModelConfig
from mapping.model.model import MapModel
from mapping.train.assign import AssignConfig, CostConfig
from mapping.train.config import AugmentConfig, DataConfig, TrainConfig
from mapping.train.run import build_trainer
from mapping.train.semisup import (
    SemisupConfig,
    config_differences,
    load_pretrained_weights,
    pretrain_overrides,
    reusable_checkpoint,
)
from mapping.train.subset import gt_subset, select_trips, trip_order
from tests._train_fixtures import write_tiny_world
from tests.test_model import CONF

ROOT = Path(__file__).resolve().parents[1]
register_configs()


def _compose(*overrides: str):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=["data_root=/data", *overrides])
    OmegaConf.resolve(cfg)
    return cfg


# ---------------------------------------------------------------- GT subsets


def _counts(n: int = 15) -> dict[str, int]:
    return {f"loc{i // 3}-trip{i % 3}": 8 + (5 * i) % 7 for i in range(n)}  # 8..14 keyframes, uneven


def test_subset_is_reproducible_nested_and_whole_trips():
    counts = _counts()
    total = sum(counts.values())
    fractions = (0.01, 0.05, 0.1, 0.25, 0.5, 0.75, 1.0)
    subsets = [select_trips(counts, f, seed=3) for f in fractions]
    assert [s.trips for s in subsets] == [select_trips(dict(reversed(counts.items())), f, seed=3).trips for f in fractions]
    for small, big in zip(subsets, subsets[1:]):
        assert set(small.trips) <= set(big.trips)  # 5 % inside 10 % inside 25 % ...
    for s in subsets:
        assert len(s.trips) >= 1 and s.keyframes == sum(counts[t] for t in s.trips) and s.total_keyframes == total
        assert s.keyframes >= s.fraction * total  # at least the fraction ...
        assert s.keyframes - counts[s.trips[-1]] < s.fraction * total or len(s.trips) == 1  # ... by the fewest trips
    assert subsets[0].trips == subsets[1].trips[:1] and len(subsets[0].trips) == 1  # 1 % of 165: one trip
    assert set(subsets[-1].trips) == set(counts) and subsets[-1].actual_fraction == 1.0


def test_subset_order_depends_on_seed_not_on_other_trips():
    counts = _counts()
    orders = {tuple(trip_order(list(counts), seed)) for seed in range(5)}
    assert len(orders) == 5
    fewer = [t for t in trip_order(list(counts), 7) if t != "loc0-trip0"]
    assert trip_order([t for t in counts if t != "loc0-trip0"], 7) == fewer  # a new trip does not reshuffle the rest


@pytest.mark.parametrize("fraction", [0.0, -0.1, 1.5])
def test_subset_fraction_errors(fraction):
    with pytest.raises(ValueError, match=r"data.gt_fraction must be in \(0, 1\]"):
        select_trips(_counts(), fraction, name="data.gt_fraction")
    with pytest.raises(ValueError, match="data.gt_fraction"):
        DataConfig(gt_fraction=fraction)


def test_subset_input_errors():
    with pytest.raises(TypeError, match="fraction must be a number"):
        select_trips(_counts(), "0.5")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="no trips"):
        select_trips({}, 0.5)
    with pytest.raises(ValueError, match="data.gt_fraction < 1 selects GT trips"):
        DataConfig(targets="pseudo", label_store="/labels", gt_fraction=0.5)


def test_gt_subset_keeps_keyframe_order():
    frames = [SimpleNamespace(sample=SimpleNamespace(trip=f"t{i % 4}", token=f"k{i}")) for i in range(20)]
    kept, subset = gt_subset(frames, 0.5, seed=1)
    assert len(subset.trips) == 2 and subset.keyframes == 10 == len(kept)
    assert [k.sample.token for k in kept] == [k.sample.token for k in frames if k.sample.trip in subset.trips]


# ---------------------------------------------------------------- init_from


@pytest.fixture(scope="module")
def tiny_model() -> ModelConfig:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(None, overrides=["+model=tiny", "model.decoder.layers=1", "model.decoder.num_queries=10"])
    return to_dataclass(cfg.model, ModelConfig)


def test_load_pretrained_weights(tmp_path, tiny_model):
    torch.manual_seed(0)
    source = MapModel(tiny_model)
    torch.save({"model": source.state_dict(), "optimizer": {}, "config": {"train": {"name": "pre"}}}, tmp_path / "ckpt.pt")
    torch.manual_seed(1)
    target = MapModel(tiny_model)
    key = next(iter(source.state_dict()))
    assert not torch.equal(target.state_dict()[key], source.state_dict()[key])
    assert load_pretrained_weights(target, tmp_path / "ckpt.pt") == {"train": {"name": "pre"}}
    for k, v in source.state_dict().items():
        assert torch.equal(target.state_dict()[k], v), k
    torch.save(source.state_dict(), tmp_path / "bare.pt")  # a bare state_dict works too
    assert load_pretrained_weights(MapModel(tiny_model), tmp_path / "bare.pt") == {}


def test_load_pretrained_weights_errors(tmp_path, tiny_model):
    with pytest.raises(FileNotFoundError, match="train.init_from: no checkpoint file at"):
        load_pretrained_weights(MapModel(tiny_model), tmp_path / "missing.pt")
    other = ModelConfig(**{**tiny_model.__dict__, "decoder": type(tiny_model.decoder)(
        **{**tiny_model.decoder.__dict__, "num_queries": 12})})  # fmt: skip
    torch.save({"model": MapModel(other).state_dict()}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"other.pt does not fit the model \(\d+ shape mismatch.*checkpoint \(12"):
        load_pretrained_weights(MapModel(tiny_model), tmp_path / "other.pt")
    state = MapModel(tiny_model).state_dict()
    state.pop(next(iter(state)))
    state["extra.weight"] = torch.zeros(1)
    torch.save(state, tmp_path / "keys.pt")
    with pytest.raises(ValueError, match="1 missing: .*1 unexpected: extra.weight"):
        load_pretrained_weights(MapModel(tiny_model), tmp_path / "keys.pt")
    torch.save({"weights": [1, 2]}, tmp_path / "junk.pt")
    with pytest.raises(ValueError, match="neither a training checkpoint nor a state_dict"):
        load_pretrained_weights(MapModel(tiny_model), tmp_path / "junk.pt")


def test_trainer_init_from_fresh_optimiser_and_resume_wins(tmp_path, tiny_model):
    world = write_tiny_world(tmp_path / "world")
    data = DataConfig(augment=AugmentConfig(enabled=False))
    plain = AssignConfig(mask_aware=False, cost=CostConfig(dice_weight=0.0))

    def trainer(**kw):
        cfg = TrainConfig(**{"batch_size": 2, "epochs": 1, "warmup_iters": 1, **kw})
        return build_trainer(world, data, cfg, tiny_model, plain, device="cpu", seed=5)

    pre = trainer(log_dir=None)
    with torch.no_grad():
        for p in pre.model.parameters():
            p.add_(torch.randn_like(p))  # weights no seed gives
    pre.state.step = 7
    ckpt = tmp_path / "pre.pt"
    torch.save(pre.state_dict(), ckpt)
    fine = trainer(log_dir=str(tmp_path / "fine"), init_from=str(ckpt))
    assert fine.state.step == 0 and not fine.optimizer.state  # fresh optimiser and counters
    assert fine.scheduler.last_epoch == 0 and fine.optimizer.param_groups[0]["lr"] == pytest.approx(2e-4)  # warm-up
    for k, v in pre.model.state_dict().items():
        assert torch.equal(fine.model.state_dict()[k], v), k
    # a resumable run in log_dir wins over init_from (the file may be gone by then)
    (tmp_path / "fine" / "checkpoints").mkdir(parents=True)
    torch.save(pre.state_dict(), tmp_path / "fine" / "checkpoints" / "last.pt")
    again = trainer(log_dir=str(tmp_path / "fine"), init_from=str(tmp_path / "deleted.pt"))
    assert again.state.step == 7


# ---------------------------------------------------------------- pre-training orchestration


def test_pretrain_overrides_forward_world_model_not_recipe():
    task = ["+exp=semisup", "world=tiny", "world.locations.count=2", "model.decoder.layers=1", "recon=cpu",
            "data_root=/x", "device=cpu", "data.gt_fraction=0.1", "train.epochs=3", "assign.mask_aware=false",
            "semisup.pretrain_overrides=[a]", "hydra.run.dir=/r", "hydra/launcher=joblib", "++seed=2"]  # fmt: skip
    out = pretrain_overrides(task, SemisupConfig(pretrain_overrides=("train.epochs=9",)))
    assert out == ["+exp=multitrip", "world=tiny", "world.locations.count=2", "model.decoder.layers=1", "recon=cpu",
                   "data_root=/x", "device=cpu", "++seed=2", "train.epochs=9"]  # fmt: skip
    assert pretrain_overrides([], SemisupConfig(pretrain_exp=("demo", "multitrip")))[0] == "+exp=[demo,multitrip]"
    with pytest.raises(ValueError, match="must not contain 'semisup'"):
        SemisupConfig(pretrain_exp=("semisup",))


def _finished_run(folder: Path, config: dict, checkpoint: bool = True) -> None:
    folder.mkdir(parents=True)
    (folder / "report.json").write_text(json.dumps({"config": config}))
    if checkpoint:
        (folder / "checkpoints").mkdir()
        (folder / "checkpoints" / "last.pt").write_bytes(b"x")


def test_reusable_checkpoint(tmp_path):
    config = {"train": {"epochs": 2, "log_every": 10}, "model": {"w": 1}}
    assert reusable_checkpoint(tmp_path / "none", config) is None
    _finished_run(tmp_path / "a", {**config, "resolved": {"label_store": "/s"}})
    assert reusable_checkpoint(tmp_path / "a", config) == tmp_path / "a" / "checkpoints" / "last.pt"
    neutral = {"train": {"epochs": 2, "log_every": 50}, "model": {"w": 1}}
    assert reusable_checkpoint(tmp_path / "a", neutral) is not None
    assert config_differences(config, {"train": {"epochs": 3, "log_every": 10}, "model": {"w": 1}}) == ["train.epochs"]
    assert config_differences(config, {**config, "assign": {"new_field": 1}}) == []  # a schema field added since
    with pytest.raises(ValueError, match=r"finished run of another config \(model.w\)"):
        reusable_checkpoint(tmp_path / "a", {**config, "model": {"w": 2}})
    _finished_run(tmp_path / "b", config, checkpoint=False)
    with pytest.raises(ValueError, match="checkpoints deleted"):
        reusable_checkpoint(tmp_path / "b", config)


def test_experiments_compose():
    cfg = _compose("+exp=semisup")
    data, train = to_dataclass(cfg.data, DataConfig), to_dataclass(cfg.train, TrainConfig)
    assert (data.targets, data.gt_fraction, data.subset_seed) == ("gt", 0.1, 0) and train.init_from is None
    assert train.name == "semisup_f0.1" and train.log_dir == "/data/runs/semisup_f0.1"
    assert to_dataclass(cfg.semisup, SemisupConfig).pretrain_exp == ("multitrip",)
    twin = _compose("+exp=gt_fraction", "data.gt_fraction=0.25")
    assert twin.train.name == "gt_f0.25" and "semisup" not in twin
    assert OmegaConf.to_container(twin.assign) == OmegaConf.to_container(cfg.assign)  # the same recipe
    assert OmegaConf.to_container(twin.model) == OmegaConf.to_container(cfg.model)
    with pytest.raises((ConfigCompositionException, ConfigKeyError)):
        _compose("+exp=semisup", "semisup.pretrain_expp=[gt]")


def _train(data_root: Path, *overrides: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "scripts/train.py", "+exp=semisup", "world=tiny", "world.locations.count=2",
           "world.locations.val_count=1", f"data_root={data_root}", f"hydra.run.dir={data_root}/hydra", "device=cpu",
           "train.batch_size=2", "train.epochs=1", "model.decoder.layers=1", "semisup.pretrain_exp=[gt]",
           *overrides]  # fmt: skip
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_semisup_pretrains_then_reuses(tmp_path):
    pre = "semisup.pretrain_overrides=['train.name=pre','train.max_steps=1']"
    first = _train(tmp_path, "data.gt_fraction=0.5", pre)
    assert first.returncode == 0, first.stderr[-3000:]
    log = first.stderr + first.stdout
    assert "pre-training first (+exp=gt world=tiny" in log and "model.decoder.layers=1" in log
    assert "GT subset (data.gt_fraction 0.5, seed 0): 1 of 2 trips, 2 of 4 keyframes" in log
    pre_report = json.loads((tmp_path / "runs" / "pre" / "report.json").read_text())
    assert pre_report["steps"] == 1 and pre_report["config"]["model"]["decoder"]["layers"] == 1
    fine = json.loads((tmp_path / "runs" / "semisup_f0.5" / "report.json").read_text())
    assert fine["train_samples"] == 2 and fine["steps"] == 1
    assert fine["config"]["train"]["init_from"] == str(tmp_path / "runs" / "pre" / "checkpoints" / "last.pt")
    second = _train(tmp_path, "data.gt_fraction=1.0", pre)  # another fraction: the pre-training is reused
    assert second.returncode == 0, second.stderr[-3000:]
    assert "reusing the finished pre-training run" in second.stderr + second.stdout
    assert json.loads((tmp_path / "runs" / "pre" / "report.json").read_text())["seconds"] == pre_report["seconds"]
    assert json.loads((tmp_path / "runs" / "semisup_f1.0" / "report.json").read_text())["train_samples"] == 4
