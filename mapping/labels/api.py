"""`make_labels(run)`: build (or reuse) a run config's pseudo-label store and score it against the GT.

What scripts/make_pseudolabels.py and the report's label runs call. This process labels its
shard of the reconstruction groups (run.labels); the process that completes the store scores
it (mapping.labels.pipeline.label_eval: Chamfer AP per split, full range and observed area,
per-keyframe coverage and stage times) and writes label_eval.json into out_dir atomically.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the labels package imports nothing of mapping.train (which mapping.run_config gathers)
    from mapping.labels.records import LabelEval
    from mapping.run_config import RunConfig

LABEL_EVAL_FILE = "label_eval.json"


def make_labels(run: RunConfig, out_dir: str | Path | None = None, overrides: Sequence[str] = ()) -> LabelEval | None:
    """The label_eval record of the finished store, or None for a shard that leaves the store unfinished."""
    t0 = time.perf_counter()
    from mapping.data.io import atomic_write_json  # noqa: PLC0415 (heavy imports)
    from mapping.data.simulate import resolve_device  # noqa: PLC0415
    from mapping.data.source import open_source  # noqa: PLC0415
    from mapping.labels.pipeline import label_eval, make_pseudolabels  # noqa: PLC0415
    from mapping.labels.post import PostConfig  # noqa: PLC0415

    if run.recon is None or run.segmenter is None:
        raise ValueError("make_labels needs the recon and segmenter groups in the run config")
    device = resolve_device(run.device)
    if device == "cpu":  # warp's CPU kernels are serial; on a shared machine torch's own threads only contend
        import torch  # noqa: PLC0415

        torch.set_num_threads(run.threads)
    store = open_source(run.source, run.data_root, world=run.world, nuscenes=run.nuscenes, device=device)
    labels = make_pseudolabels(store, run.recon, run.segmenter, run.post or PostConfig(), run.data_root, run.labels,
                               device=device)  # fmt: skip
    if labels is None:
        print("shard done; other shards are still running")
        return None
    report = label_eval(labels, store, overrides, wall_s=time.perf_counter() - t0)
    cov = report.ap["all"].coverage
    print(f"label store {labels.root}: {cov.n} keyframes, mean coverage {cov.mean or 0.0:.3f}; "
          f"{report.timings.wall_s:.1f} s in this run")
    print(report.markdown)
    if out_dir is not None:
        atomic_write_json(Path(out_dir) / LABEL_EVAL_FILE, report.to_json())
        print(f"wrote {Path(out_dir) / LABEL_EVAL_FILE}")
    return report
