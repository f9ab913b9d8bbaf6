"""One typed run config per entry: composed once, every stage's schema filled, Hydra's own keys refused."""

from __future__ import annotations

import pytest

from engine.recon.config import ReconConfig
from mapping.report.worker import run_in_process
from mapping.run_config import RunConfig, compose_run
from mapping.train.config import DataConfig, TrainConfig


def test_compose_run_converts_every_group_once():
    run = compose_run(["+exp=[demo,multitrip]", "recon=cpu", "data_root=/data", "seed=3", "threads=2"])
    assert isinstance(run, RunConfig) and isinstance(run.recon, ReconConfig) and isinstance(run.train, TrainConfig)
    assert run.recon.multi_trip and run.recon.spacing == 0.1 and run.recon_choice == "cpu"
    assert isinstance(run.data, DataConfig) and run.data.targets == "pseudo" and run.data.min_coverage == 0.5
    assert run.seed == 3 and run.threads == 2 and run.data_root == "/data" and run.semisup is None
    assert run.train.log_dir == "/data/runs/multitrip"  # interpolations resolved against the root
    assert run.container["train"]["log_dir"] == "/data/runs/multitrip" and "hydra" not in run.container
    semi = compose_run(["+exp=semisup", "data_root=/data"])
    assert semi.semisup is not None and semi.semisup.pretrain_exp == ("multitrip",)
    assert semi.train.name == "semisup_f0.1"
    with pytest.raises(ValueError, match="Hydra's own settings cannot be composed"):
        compose_run(["+exp=gt", "hydra.run.dir=/x"])


def test_worker_refuses_an_unknown_script():
    with pytest.raises(ValueError, match="unknown report run script 'evaluate'"):
        run_in_process("evaluate", ["data_root=/data"], None)
