"""One process owns a run folder: a second gets a clear error, stale locks are taken over; resume semantics."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mapping.train import rundir
from mapping.train.assign import AssignConfig
from mapping.train.config import AugmentConfig, DataConfig, TrainConfig
from mapping.train.assign import CostConfig
from mapping.train.run import build_trainer
from mapping.train.rundir import LOCK_FILE, RunLock, RunLockedError
from mapping.train.trainer import ResumeConfigError
from tests._train_fixtures import write_tiny_world
from tests.test_train_loop import tiny_model  # noqa: F401 (a fixture)

ROOT = Path(__file__).resolve().parents[1]
PLAIN = AssignConfig(mask_aware=False, cost=CostConfig(dice_weight=0.0))
NO_AUG = DataConfig(augment=AugmentConfig(enabled=False))

HOLDER = """
import sys, time
from mapping.train.rundir import RunLock
RunLock.acquire(sys.argv[1])
print("held", flush=True)
time.sleep(60)
"""


def _hold_in_child(log_dir: Path) -> subprocess.Popen:
    """Another process holding the run folder's lock (until killed)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    child = subprocess.Popen([sys.executable, "-c", HOLDER, str(log_dir)], stdout=subprocess.PIPE, text=True, env=env)
    assert child.stdout.readline().strip() == "held"
    return child


def _write_lock(log_dir: Path, **fields) -> Path:
    log_dir.mkdir(parents=True, exist_ok=True)
    record = {"pid": 1, "host": socket.gethostname(), "started": "2020-01-01T00:00:00Z", "pid_start": None,
              "command": "x", **fields}
    (log_dir / LOCK_FILE).write_text(json.dumps(record))
    return log_dir / LOCK_FILE


def test_a_second_process_gets_a_clear_error(tmp_path):
    child = _hold_in_child(tmp_path / "run")
    try:
        with pytest.raises(RunLockedError, match=rf"in use by pid {child.pid} on host {socket.gethostname()}.*"
                                                 rf"{LOCK_FILE}.*train.name"):
            RunLock.acquire(tmp_path / "run")
        with pytest.raises(RunLockedError, match=f"pid {child.pid}"):
            RunLock.check(tmp_path / "run")
    finally:
        child.kill()
        child.wait()
    lock = RunLock.acquire(tmp_path / "run")  # killed with SIGKILL: its lock is stale now
    assert json.loads((tmp_path / "run" / LOCK_FILE).read_text())["pid"] == os.getpid()
    lock.release()
    assert not (tmp_path / "run" / LOCK_FILE).exists()


def test_stale_locks_are_taken_over(tmp_path, monkeypatch):
    _write_lock(tmp_path / "a", pid=_pid_of_a_finished_process())  # this host, pid gone
    RunLock.acquire(tmp_path / "a").release()
    # this host, pid alive but a different process (reused pid: its start time differs)
    _write_lock(tmp_path / "b", pid=os.getpid(), pid_start="1")
    RunLock.acquire(tmp_path / "b").release()
    # another host: stale only when its heartbeat is old
    path = _write_lock(tmp_path / "c", host="elsewhere", pid=os.getpid())
    with pytest.raises(RunLockedError, match="pid .* on host elsewhere"):
        RunLock.acquire(tmp_path / "c")
    old = time.time() - rundir.STALE_S - 10
    os.utime(path, (old, old))
    RunLock.acquire(tmp_path / "c").release()
    # a live process of this host (its start time matches) is not stale
    _write_lock(tmp_path / "d", pid=os.getppid(), pid_start=rundir._start_time(os.getppid()))
    with pytest.raises(RunLockedError, match=f"pid {os.getppid()}"):
        RunLock.acquire(tmp_path / "d")


def test_reentrant_in_one_process_and_folder_removed_when_empty(tmp_path):
    a = RunLock.acquire(tmp_path / "runs" / "x")
    b = RunLock.acquire(tmp_path / "runs" / "x")
    assert a is b and a.count == 2
    b.release()
    assert (tmp_path / "runs" / "x" / LOCK_FILE).exists()
    a.release()
    assert not (tmp_path / "runs" / "x").exists()  # created by the lock, left empty: removed
    (tmp_path / "kept").mkdir()
    RunLock.acquire(tmp_path / "kept").release()
    assert (tmp_path / "kept").is_dir()  # existed before: kept


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return write_tiny_world(tmp_path_factory.mktemp("world"))


def _trainer(world, model_cfg, config=None, **train):
    cfg = TrainConfig(**{"batch_size": 2, "epochs": 1, "warmup_iters": 1, **train})
    return build_trainer(world, NO_AUG, cfg, model_cfg, PLAIN, device="cpu", seed=0, config=config)


def test_trainer_refuses_a_folder_in_use_and_leaves_nothing(world, tiny_model, tmp_path):
    child = _hold_in_child(tmp_path / "runs" / "busy")
    try:
        with pytest.raises(RunLockedError, match=f"pid {child.pid}"):
            _trainer(world, tiny_model, log_dir=str(tmp_path / "runs" / "busy"))
    finally:
        child.kill()
        child.wait()
    assert sorted(p.name for p in (tmp_path / "runs" / "busy").iterdir()) == [LOCK_FILE]  # the other's, untouched
    # the Trainer holds the folder from its start to the end of fit()
    mine = _trainer(world, tiny_model, log_dir=str(tmp_path / "runs" / "mine"))
    assert json.loads((tmp_path / "runs" / "mine" / LOCK_FILE).read_text())["pid"] == os.getpid()
    mine.close()
    assert not (tmp_path / "runs" / "mine").exists()
    # a run that fails before training (a missing init_from) leaves no runs/<name>/ (no tb/ stub, no lock)
    with pytest.raises(FileNotFoundError, match="train.init_from"):
        _trainer(world, tiny_model, log_dir=str(tmp_path / "runs" / "new"), init_from=str(tmp_path / "none.pt"))
    assert not (tmp_path / "runs" / "new").exists()


def _pid_of_a_finished_process() -> int:
    return int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout)


def test_resume_under_another_config_is_an_error_unless_forced(world, tiny_model, tmp_path):
    log_dir = str(tmp_path / "run")
    # a run killed while writing last.pt left a temporary; a live writer's (this pid) must stay
    folder = tmp_path / "run" / "checkpoints"
    folder.mkdir(parents=True)
    stale = folder / f".last.pt.{socket.gethostname()}~{_pid_of_a_finished_process()}~abc.tmp"
    live = folder / f".last.pt.{socket.gethostname()}~{os.getpid()}~def.tmp"
    stale.write_bytes(b"half"), live.write_bytes(b"half")
    saved = {"train": {"lr": 1, "max_steps": 0}, "data": {"num_workers": 0}, "data_root": "/a"}
    first = _trainer(world, tiny_model, config=saved, log_dir=log_dir)
    assert not stale.exists() and live.exists()
    live.unlink()
    first.fit()
    assert torch.load(folder / "last.pt", weights_only=True)["state"]["step"] == 2
    report = (tmp_path / "run" / "report.json").read_bytes()
    with pytest.raises(ResumeConfigError, match=r"run/checkpoints/last.pt: .*another config .*train.lr.*"
                                                r"train.resume=force"):
        _trainer(world, tiny_model, config={"train": {"lr": 2}}, log_dir=log_dir)
    assert (tmp_path / "run" / "report.json").read_bytes() == report and not (tmp_path / "run" / LOCK_FILE).exists()
    # neutral keys (where data and logs are, max_steps, worker count) may change
    neutral = {"train": {"lr": 1, "max_steps": 5}, "data": {"num_workers": 2}, "data_root": "/b"}
    again = _trainer(world, tiny_model, config=neutral, log_dir=log_dir)
    assert again.state.step == 2
    again.close()
    forced = _trainer(world, tiny_model, config={"train": {"lr": 2}}, log_dir=log_dir, resume="force")
    assert forced.state.step == 2 and forced.cfg.resume == "force"
    forced.close()
    fresh = _trainer(world, tiny_model, config={"train": {"lr": 2}}, log_dir=log_dir, resume=False)
    assert fresh.state.step == 0
    fresh.close()


@pytest.mark.parametrize("value, expected", [(True, True), ("true", True), ("False", False), ("force", "force")])
def test_resume_values(value, expected):
    assert TrainConfig(resume=value).resume == expected


def test_resume_value_errors():
    with pytest.raises(ValueError, match="train.resume must be true, false or 'force', got 'sometimes'"):
        TrainConfig(resume="sometimes")
