"""Timing and reporting helpers of the bench_* scripts: synchronised timings, the device's name, JSON out.

Timings synchronise the device around what they measure (CUDA work is asynchronous), warm
up first, and report medians; ratios are against a baseline measured in the same process.
Every scripts/bench_*.py times through these helpers:
- `sample_times` / `median_time`: one callable, every timed call's seconds or their median;
- `interleaved_times`: several callables taking turns call by call (load and clocks hit them alike);
- `timed_windows`: seconds per call over windows of calls (synchronised only at the windows' ends);
- `Stopwatch`: the wall and process CPU seconds of a with-block, synchronised at both ends;
- `Phases`: a per-phase breakdown of a repeated step (one Stopwatch per named phase).
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable, Mapping

import torch

from mapping.data.io import atomic_write_json


def sync(device) -> None:
    """Wait for the device's queued work (no-op on the CPU; None: the CPU)."""
    if device is None:
        return
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class Stopwatch:
    """`with Stopwatch(device) as sw: ...`: sw.seconds (wall) and sw.cpu_seconds (this process's CPU time)
    of the block, the device synchronised at its start and end (sync_start / sync_end False: not there,
    e.g. to time the host's part of work that leaves queued device work to whatever follows)."""

    def __init__(self, device=None, sync_start: bool = True, sync_end: bool = True):
        self.device, self.sync_start, self.sync_end = device, sync_start, sync_end
        self.seconds = self.cpu_seconds = float("nan")

    def __enter__(self) -> Stopwatch:
        if self.sync_start:
            sync(self.device)
        self._t0, self._c0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc) -> None:
        if self.sync_end:
            sync(self.device)
        self.seconds = time.perf_counter() - self._t0
        self.cpu_seconds = time.process_time() - self._c0


def sample_times(fn: Callable[[], object], device, warmup: int, reps: int,
                 after_warmup: Callable[[], None] | None = None) -> list[float]:
    """Seconds of each of `reps` synchronised calls of fn, after `warmup` untimed calls
    (after_warmup, if given, runs between the two, e.g. to reset memory statistics)."""
    for _ in range(warmup):
        fn()
    if after_warmup is not None:
        after_warmup()
    times = []
    for _ in range(reps):
        with Stopwatch(device) as sw:
            fn()
        times.append(sw.seconds)
    return times


def median_time(fn: Callable[[], object], device, warmup: int, reps: int) -> float:
    """Median seconds of one synchronised call of fn, after `warmup` calls."""
    return statistics.median(sample_times(fn, device, warmup, reps))


def interleaved_times(fns: Mapping[str, Callable[[], object]], device, warmup: int, reps: int,
                      sync_end: bool = True) -> dict[str, list[float]]:
    """Seconds of each synchronised call per name: the callables take turns call by call, `warmup`
    untimed rounds first, so that drift of the machine (other jobs, clocks) hits every one alike
    (sync_end False: the host's time, the device synchronised only before each call)."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for i in range(warmup + reps):
        for k, fn in fns.items():
            with Stopwatch(device, sync_end=sync_end) as sw:
                fn()
            if i >= warmup:
                times[k].append(sw.seconds)
    return times


def timed_windows(fn: Callable[[], object], device, windows: int, per_window: int) -> list[float]:
    """Seconds per call, one value per window of per_window calls (synchronised at the window's ends)."""
    out = []
    for _ in range(windows):
        with Stopwatch(device) as sw:
            for _ in range(per_window):
                fn()
        out.append(sw.seconds / per_window)
    return out


class Phases:
    """Per-phase breakdown of a repeated step: `with phases("forward"): ...` inside the step, the device
    synchronised around each phase unless sync_start / sync_end say not (Stopwatch); a phase may wrap
    others (e.g. "total" around the step). Nothing is recorded while `recording` is False (warm-up)."""

    def __init__(self, device, names: tuple[str, ...] = ()):
        self.device = device
        self.recording = True
        self.seconds: dict[str, list[float]] = {k: [] for k in names}
        self.cpu_seconds: dict[str, list[float]] = {k: [] for k in names}

    def __call__(self, name: str, sync_start: bool = True, sync_end: bool = True) -> _Phase:
        return _Phase(self, name, self.device, sync_start, sync_end)

    def medians(self) -> dict[str, float]:
        """Median seconds per phase, in the order the phases were named or first met."""
        return {k: statistics.median(v) for k, v in self.seconds.items() if v}

    def cpu_medians(self) -> dict[str, float]:
        return {k: statistics.median(v) for k, v in self.cpu_seconds.items() if v}


class _Phase(Stopwatch):
    def __init__(self, phases: Phases, name: str, device, sync_start: bool, sync_end: bool):
        super().__init__(device, sync_start, sync_end)
        self.phases, self.name = phases, name

    def __exit__(self, *exc) -> None:
        super().__exit__(*exc)
        if self.phases.recording and not exc[0]:
            self.phases.seconds.setdefault(self.name, []).append(self.seconds)
            self.phases.cpu_seconds.setdefault(self.name, []).append(self.cpu_seconds)


def device_name(device) -> str:
    """The GPU's name, or the CPU's with its core count and torch's thread count."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return (f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
            f"{torch.get_num_threads()} torch threads)")


def write_json(path: str | os.PathLike | None, obj) -> None:
    """obj as JSON at path, written atomically (mapping.data.io); nothing when path is None."""
    if path is not None:
        atomic_write_json(path, obj)
