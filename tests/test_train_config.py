"""Composition of the root config with the training groups and the experiments."""

from __future__ import annotations

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from mapping.configs import register_configs, to_dataclass
from mapping.model.config import ModelConfig
from mapping.train.assign import AssignConfig
from mapping.train.config import DataConfig, TrainConfig
from tests.test_model import CONF


def _compose(*overrides: str):
    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=["data_root=/data", *overrides])
    OmegaConf.resolve(cfg)
    return (
        to_dataclass(cfg.data, DataConfig),
        to_dataclass(cfg.train, TrainConfig),
        to_dataclass(cfg.assign, AssignConfig),
        to_dataclass(cfg.model, ModelConfig),
    )


def test_defaults():
    data, train, assign, model = _compose()
    assert data.targets == "gt" and train.name == "default" and train.log_dir == "/data/runs/default"
    assert train.lr == 6e-4 and train.epochs == 24 and train.loss.bev_pos_weight == 4.0
    assert model.decoder.embed_dims == 64  # the tiny preset is the CPU default


@pytest.mark.parametrize(
    "exp,targets,store,tau",
    [("gt", "gt", None, 0.0), ("naive_single", "pseudo", "auto", 0.5),
     ("naive_multi", "pseudo", "auto", 0.5)],
)  # fmt: skip
def test_experiments(exp, targets, store, tau):
    data, train, assign, _ = _compose(f"+exp={exp}")
    assert (data.targets, data.label_store, data.min_coverage) == (targets, store, tau)
    assert train.name == exp and train.log_dir == f"/data/runs/{exp}"
    assert not assign.mask_aware and assign.cost.dice_weight == 0.0  # plain MapTRv2 Hungarian
    assert data.pv_targets == "projected" and train.loss.dice_weight == 0.0 and train.loss.dir_mode == "target"


def test_overrides_and_typos():
    _, train, _, model = _compose("+exp=gt", "model=r50", "train.batch_size=1")
    assert model.decoder.layers == 6 and train.batch_size == 1
    with pytest.raises(ConfigCompositionException):
        _compose("train.lrr=1.0")  # misspelt key: rejected by the schema
    with pytest.raises(ValueError, match="data.min_coverage"):
        _compose("+exp=naive_single", "data.min_coverage=1.5")
    with pytest.raises(ValueError, match="train.loss.dir_mode"):
        _compose("train.loss.dir_mode=both")
