"""A report run in its own process: the library entry point (train / make_labels) on the composed config.

The report never shells out to the entry scripts: each run (or label shard) is a spawned
process that composes conf/config.yaml with the run's overrides (mapping.run_config.compose_run)
and calls mapping.train.api.train or mapping.labels.api.make_labels, exactly what
scripts/train.py / scripts/make_pseudolabels.py call with the same overrides. A process per run
keeps runs side by side on one GPU apart (CUDA memory, torch threads, globals) and lets the
scheduler stop one at a deadline. Its stdout and stderr go to the run's log file.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path

STOP_GRACE_S = 20.0  # after SIGTERM, before SIGKILL


def _redirect(log_path: str) -> None:
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    sys.stdout.flush(), sys.stderr.flush()
    os.dup2(fd, 1), os.dup2(fd, 2)
    os.close(fd)
    sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
    sys.stderr = os.fdopen(2, "w", buffering=1, closefd=False)


def run_in_process(script: str, overrides: Sequence[str], out_dir: str | None) -> None:
    """One run here and now: compose, convert once, call the library (train | labels)."""
    from mapping.run_config import compose_run  # noqa: PLC0415 (heavy)

    run = compose_run(list(overrides))
    if script == "train":
        from mapping.train.api import train  # noqa: PLC0415

        train(run, list(overrides))
    elif script == "labels":
        from mapping.labels.api import make_labels  # noqa: PLC0415

        make_labels(run, out_dir, list(overrides))
    else:
        raise ValueError(f"unknown report run script {script!r} (train | labels)")


def _child(script: str, overrides: list[str], out_dir: str | None, log_path: str, cwd: str) -> None:
    _redirect(log_path)
    os.chdir(cwd)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", force=True)
    print("[report worker]", script, " ".join(overrides), flush=True)
    try:
        run_in_process(script, overrides, out_dir)
    except BaseException:  # the log keeps the traceback; the exit code tells the scheduler
        traceback.print_exc()
        sys.stdout.flush(), sys.stderr.flush()
        os._exit(1)
    sys.stdout.flush(), sys.stderr.flush()


def start(script: str, overrides: Sequence[str], out_dir: str | Path | None, log_path: str | Path,
          cwd: str | Path) -> multiprocessing.process.BaseProcess:  # fmt: skip
    """Start one run in a spawned process (a fresh interpreter: no CUDA state or threads inherited)."""
    ctx = multiprocessing.get_context("spawn")
    proc = ctx.Process(target=_child, args=(script, list(overrides), None if out_dir is None else str(out_dir),
                                            str(log_path), str(cwd)), daemon=False)  # fmt: skip
    proc.start()
    return proc


def stop(proc: multiprocessing.process.BaseProcess, grace_s: float = STOP_GRACE_S) -> None:
    """SIGTERM, then SIGKILL after grace_s (a training run keeps its last epoch checkpoint)."""
    if proc.is_alive():
        proc.terminate()
        proc.join(grace_s)
    if proc.is_alive():
        proc.kill()
        proc.join()
