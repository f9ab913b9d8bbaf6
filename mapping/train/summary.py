"""The lines a training run ends with: its validation table once, and where its files are.

    run demo: 14 epochs, 2310 steps in 5.2 min on cpu x 1
    validation (epoch 14, step 2310, 33 samples):
    | mode | divider | ... |
    report       data/runs/demo/report.md (report.json)
    checkpoints  data/runs/demo/checkpoints/last.pt (+ epoch_<k>.pt)
    TensorBoard  tensorboard --logdir data/runs/demo/tb
    predictions  python scripts/predict.py --checkpoint data/runs/demo/checkpoints/last.pt

Paths are shown relative to the working directory when they lie below it (as the user typed
data_root), absolute otherwise.
"""

from __future__ import annotations

import os
import shlex
from pathlib import Path

from mapping.train.run_report import RunReport


def shown_path(path: str | Path, cwd: str | Path | None = None) -> str:
    """`path` relative to cwd (default: the working directory) when below it, else absolute."""
    path = Path(path).absolute()
    base = Path(cwd or os.getcwd()).absolute()
    try:
        return path.relative_to(base).as_posix()
    except ValueError:
        return path.as_posix()


def run_summary(report: RunReport, log_dir: str | Path | None, cwd: str | Path | None = None) -> str:
    """Text of the run's end: one line about the run, the last validation table, the paths of its files."""
    epochs = f"{report.epochs} epoch{'s' if report.epochs != 1 else ''}"
    lines = [f"run {report.name}: {epochs}, {report.steps} steps in {report.seconds / 60:.1f} min "
             f"on {report.device} x {report.world_size}"]  # fmt: skip
    if report.evals:
        last = report.evals[-1]
        lines += [f"validation (epoch {last.epoch}, step {last.step}, {report.val_samples} samples):",
                  last.markdown.rstrip("\n")]  # fmt: skip
    else:
        lines.append("no validation split: no AP")
    if log_dir is None:
        lines.append("no files written (train.log_dir is not set)")
        return "\n".join(lines) + "\n"
    log_dir = Path(log_dir)
    ckpt = log_dir / "checkpoints" / "last.pt"
    rows = [("report", f"{shown_path(log_dir / 'report.md', cwd)} ({(log_dir / 'report.json').name})"),
            ("checkpoints", f"{shown_path(ckpt, cwd)} (+ epoch_<k>.pt)"),
            ("TensorBoard", f"tensorboard --logdir {shlex.quote(shown_path(log_dir / 'tb', cwd))}")]  # fmt: skip
    if ckpt.is_file():
        rows.append(("predictions", f"python scripts/predict.py --checkpoint {shlex.quote(shown_path(ckpt, cwd))}"))
    lines += [f"{name:<12} {text}" for name, text in rows]
    return "\n".join(lines) + "\n"
