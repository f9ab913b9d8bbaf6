"""kill -9 in the middle of simulate.py, make_pseudolabels.py and train.py, rerun: the same outputs as one run.

Each entry script runs as a subprocess on the tiny world and is killed with SIGKILL once it
has written part of its output (a trip folder under construction, a reconstruction
checkpoint, the first epoch's checkpoint); the same command then runs to the end, and its
outputs are compared with those of an uninterrupted run in another data root. The rerun
also has to clean what the killed process left: its .partial folder and its run lock.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
WORLD = ["world=tiny", "world.trips.per_location=2", "device=cpu"]


def _cmd(script: str, data_root: Path, *overrides: str) -> list[str]:
    return [sys.executable, f"scripts/{script}", *WORLD, f"data_root={data_root}",
            f"hydra.run.dir={data_root}/hydra/{script}", *overrides]  # fmt: skip


def _run(cmd: list[str]) -> None:
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]


def _kill_when(cmd: list[str], ready: Callable[[], bool], log: Path, timeout: float = 900.0) -> None:
    """Start cmd, SIGKILL it as soon as ready() holds; fails if it ended first (nothing was interrupted)."""
    with open(log, "w") as out:  # a file, not a pipe: a full pipe would stall the child before its kill point
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
    t0 = time.monotonic()
    try:
        while not ready():
            if proc.poll() is not None:
                pytest.fail(f"{cmd[1]} ended (rc {proc.returncode}) before it was killed: {log.read_text()[-2000:]}")
            if time.monotonic() - t0 > timeout:
                pytest.fail(f"{cmd[1]}: nothing to kill at after {timeout} s")
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL


def _files(root: Path, skip_suffix: str = "") -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and not (skip_suffix and p.name.endswith(skip_suffix))}  # fmt: skip


def _any(pattern_root: Path, glob: str, test: Callable[[Path], bool] = lambda p: True) -> Callable[[], bool]:
    return lambda: any(test(p) for p in pattern_root.glob(glob))


@pytest.mark.slow
def test_simulate_killed_mid_trip_resumes_to_identical_bytes(tmp_path):
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    _run(_cmd("simulate.py", straight))
    # a trip folder under construction with images in it: kill there
    partial = _any(killed, "worlds/*/*/.*.partial", lambda p: any(p.glob("CAM_FRONT/*.png")))
    _kill_when(_cmd("simulate.py", killed), partial, tmp_path / "killed.log")
    assert list(killed.glob("worlds/*/*/.*.partial")) and not list(killed.glob("worlds/*/world.json"))
    _run(_cmd("simulate.py", killed))
    assert not list(killed.glob("worlds/**/.*.partial"))  # the killed run's temporary is gone
    a, b = _files(straight / "worlds", ".lock"), _files(killed / "worlds", ".lock")  # the world's build lock
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)


@pytest.mark.slow
def test_labels_killed_mid_reconstruction_resume_to_identical_labels(tmp_path):
    labels = ["recon=tiny", "recon.checkpoint_every=10"]
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    _run(_cmd("simulate.py", straight))
    shutil.copytree(straight / "worlds", killed / "worlds")
    _run(_cmd("make_pseudolabels.py", straight, *labels))
    _kill_when(_cmd("make_pseudolabels.py", killed, *labels), _any(killed, "recon/*/*/*/checkpoint.pt"),
               tmp_path / "killed.log")
    assert not list(killed.glob("labels/*/*/index.json"))
    _run(_cmd("make_pseudolabels.py", killed, *labels))
    a, b = _files(straight / "labels"), _files(killed / "labels")
    stores = [k for k in a if k.endswith(".npz")]
    assert stores and a.keys() == b.keys()
    assert all(a[k] == b[k] for k in stores)  # every pseudo-label byte-identical
    index = [k for k in a if k.endswith("index.json")]
    assert index and all(a[k] == b[k] for k in index)


def test_training_killed_after_an_epoch_resumes_to_the_same_weights(tmp_path):
    train = ["+exp=gt", "train.batch_size=2", "train.epochs=3", "train.checkpoint_every=1", "train.name=r",
             "model.decoder.layers=1"]  # fmt: skip
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    _run(_cmd("simulate.py", straight))
    shutil.copytree(straight / "worlds", killed / "worlds")
    _run(_cmd("train.py", straight, *train))
    run = killed / "runs" / "r"
    _kill_when(_cmd("train.py", killed, *train), lambda: (run / "checkpoints" / "epoch_1.pt").is_file(),
               tmp_path / "killed.log")
    assert (run / "run.lock").is_file() and not (run / "report.json").exists()  # the killed run's lock is left
    _run(_cmd("train.py", killed, *train))  # takes the stale lock over, resumes from the last checkpoint
    assert not (run / "run.lock").exists()
    a = torch.load(straight / "runs" / "r" / "checkpoints" / "last.pt", weights_only=True)
    b = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert a["state"]["step"] == b["state"]["step"] and a["state"]["epoch"] == b["state"]["epoch"] == 3
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    for k in ("step", "epoch"):
        assert [h[k] for h in a["state"]["history"]] == [h[k] for h in b["state"]["history"]]


def test_stale_partial_folders_are_removed_live_ones_kept(tmp_path):
    """What a killed atomic_directory leaves (its pid is gone) goes at the next build of that folder; a live
    builder's temporary (this pid) and other folders' stay."""
    from mapping.data.io import atomic_directory

    host = socket.gethostname()
    gone = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout)  # fmt: skip
    stale, live = tmp_path / f".trip.{host}~{gone}~ab.partial", tmp_path / f".trip.{host}~{os.getpid()}~cd.partial"
    other = tmp_path / f".trip2.{host}~{gone}~ef.partial"
    for folder in (stale, live, other):
        (folder / "CAM_FRONT").mkdir(parents=True)
    with atomic_directory(tmp_path / "trip") as tmp:
        (tmp / "x.txt").write_text("done")
    assert not stale.exists() and live.is_dir() and other.is_dir() and (tmp_path / "trip" / "x.txt").is_file()
