"""Timing and reporting helpers of the bench_* scripts: synchronised medians, the device's name, JSON out.

Timings synchronise the device around what they measure (CUDA work is asynchronous), warm
up first, and report medians; ratios are against a baseline measured in the same process.
"""

from __future__ import annotations

import os
import platform
import statistics
import time

import torch

from mapping.data.io import atomic_write_json


def sync(device) -> None:
    """Wait for the device's queued work (no-op on the CPU)."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def median_time(fn, device, warmup: int, reps: int) -> float:
    """Median seconds of one synchronised call of fn, after `warmup` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def timed_windows(fn, device, windows: int, per_window: int) -> list[float]:
    """Seconds per call, one value per window of per_window calls (synchronised at the window's ends)."""
    out = []
    for _ in range(windows):
        sync(device)
        t0 = time.perf_counter()
        for _ in range(per_window):
            fn()
        sync(device)
        out.append((time.perf_counter() - t0) / per_window)
    return out


def device_name(device) -> str:
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def write_json(path: str | os.PathLike | None, obj) -> None:
    """obj as JSON at path, written atomically (mapping.data.io); nothing when path is None."""
    if path is not None:
        atomic_write_json(path, obj)
