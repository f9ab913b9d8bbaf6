"""Warp start-up: quiet on a CPU-only machine, every other native message kept."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from engine.kernels import device

REPO = Path(__file__).resolve().parents[1]


def test_fresh_process_prints_no_driver_warning():
    code = "from engine.kernels.device import available_devices; print(available_devices())"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("WARP_VERBOSE", None)
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, check=True)
    assert device.NO_DRIVER_WARNING not in out.stderr and "Warp CUDA warning" not in out.stderr
    assert "'cpu'" in out.stdout


def test_only_the_missing_driver_line_is_dropped(monkeypatch, capfd):
    def fake_init():  # warp's native code writes to file descriptor 2, past sys.stderr
        os.write(2, f"{device.NO_DRIVER_WARNING}. GPU execution will not be available.\n".encode())
        os.write(2, b"Warp CUDA error: something else\n")

    monkeypatch.setattr(device.wp, "init", fake_init)
    device._init_without_driver_warning()
    err = capfd.readouterr().err
    assert device.NO_DRIVER_WARNING not in err and "Warp CUDA error: something else" in err


def test_init_failure_restores_stderr(monkeypatch, capfd):
    def failing_init():
        os.write(2, b"native trouble\n")
        raise RuntimeError("warp init failed")

    monkeypatch.setattr(device.wp, "init", failing_init)
    with pytest.raises(RuntimeError, match="warp init failed"):
        device._init_without_driver_warning()
    os.write(2, b"after\n")
    err = capfd.readouterr().err
    assert "native trouble" in err and "after" in err
