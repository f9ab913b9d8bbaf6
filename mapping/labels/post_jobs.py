"""Post-processing of a finished reconstruction group, as a job for a worker process (mapping.labels.pipeline).

Light to import (no torch or warp): a spawned worker unpickles `post_group` from here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from mapping.conventions import BevGrid
from mapping.labels.post import PostConfig, postprocess
from mapping.labels.records import StoredBev
from mapping.labels.store import write_label


@dataclass(frozen=True)
class PostJob:
    """What a post-processing worker needs of one finished group (picklable)."""

    label_root: Path
    bev_files: tuple[tuple[str, Path], ...]  # (keyframe token, its stored BEV)
    post_cfg: PostConfig
    grid: BevGrid
    pad_px: int


def post_group(job: PostJob) -> tuple[dict, dict, dict]:
    """Post-process a group's keyframes into labels: (coverage, wall seconds, CPU seconds) per token."""
    coverage, seconds, cpu = {}, {}, {}
    for token, path in job.bev_files:
        bev = StoredBev.read(path)
        t0, c0 = time.perf_counter(), time.process_time()
        label = postprocess(bev.classes, bev.observed, job.post_cfg, job.grid, job.pad_px)
        seconds[token] = time.perf_counter() - t0
        cpu[token] = time.process_time() - c0  # steadier than the wall clock on a shared machine
        write_label(job.label_root, token, label, job.grid)
        coverage[token] = float(label.coverage)
    return coverage, seconds, cpu
