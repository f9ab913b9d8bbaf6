"""Schema of the `report` group (conf/report/*.yaml): which runs make the paper's tables and figures.

A preset names runs (an id -> the script and its overrides) and, per table or figure, the
rows that read them. Run overrides may refer to other runs: `{run:ID}` is that run's folder
(e.g. train.init_from={run:multitrip}/checkpoints/last.pt), `{store:ID}` the label store a
label run made. The Fig. 7 runs are generated: one semi-supervised and one GT-only run per
fraction (mapping.report.runs.plan).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Optional

SCRIPTS = ("train", "labels")  # scripts/train.py, scripts/make_pseudolabels.py
_ID = re.compile(r"^[A-Za-z0-9_.-]+$")


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _tuple(obj: object, name: str) -> None:
    value = getattr(obj, name)
    if not isinstance(value, tuple):
        object.__setattr__(obj, name, tuple(value))


# RunSpec, Row and CurveConfig are not frozen: OmegaConf makes the nodes it creates for frozen
# dataclasses inside dicts / lists / Optional fields read-only, so a preset could not fill them.
@dataclass
class RunSpec:
    """One run: which script, with which overrides (after the preset's common ones)."""

    script: str = "train"
    overrides: tuple[str, ...] = ()
    # an existing run's folder (its train.log_dir / Hydra run dir), e.g. a job of a
    # `scripts/train.py -m ...` multirun: read from there (and run into it when missing)
    # instead of <runs_dir>/<preset>/<id>-<hash>
    folder: Optional[str] = None

    def __post_init__(self) -> None:
        _tuple(self, "overrides")
        _check(self.script in SCRIPTS, f"report.runs.*.script must be one of {SCRIPTS}, got {self.script!r}")


@dataclass
class Row:
    """A table row (or figure curve) and the run it reads; group: a column group of Tab. S1."""

    label: str = ""
    run: str = ""
    group: str = ""

    def __post_init__(self) -> None:
        _check(bool(self.label) and bool(self.run), f"report rows need a label and a run, got {self!r}")


@dataclass
class CurveConfig:
    """Fig. 7: semi-supervised fine-tuning vs GT-only training over GT fractions."""

    fractions: tuple[float, ...] = (0.05, 0.1, 0.25, 0.5, 1.0)
    pretrain: str = "multitrip"  # run id whose last checkpoint initialises every fine-tuning run
    semisup: tuple[str, ...] = ("+exp=semisup",)  # + data.gt_fraction, train.init_from (generated)
    gt_only: tuple[str, ...] = ("+exp=gt_fraction",)  # + data.gt_fraction (generated)
    gt_full_run: Optional[str] = None  # run id standing in for the GT-only run at fraction 1 (e.g. Tab. 2's gt)
    # epochs of a run at fraction f: round(base_epochs / f) when scale_epochs, so every point gets about
    # as many optimiser steps as the full set (a smaller labelled set is trained for more epochs)
    base_epochs: int = 0  # 0: leave train.epochs to the overrides
    scale_epochs: bool = False
    base_checkpoint_every: int = 0  # with scale_epochs: train.checkpoint_every = round(this / f); 0: not set
    # a third curve: GT-only runs that also train the pre-training run's steps (train.extend_by_steps_of),
    # so that both curves get as many optimiser steps in all (gt_steps_f<f>)
    equal_steps_control: bool = False

    def __post_init__(self) -> None:
        _tuple(self, "fractions")
        _tuple(self, "semisup")
        _tuple(self, "gt_only")
        _check(len(self.fractions) > 0, "report.fig7.fractions must not be empty")
        for f in self.fractions:
            _check(0.0 < f <= 1.0, f"report.fig7.fractions must lie in (0, 1], got {f}")
        _check(len(set(self.fractions)) == len(self.fractions), f"report.fig7.fractions repeat: {self.fractions}")
        _check(self.base_epochs >= 0, f"report.fig7.base_epochs must be >= 0, got {self.base_epochs}")
        _check(not self.scale_epochs or self.base_epochs > 0, "report.fig7.scale_epochs needs base_epochs > 0")
        every = self.base_checkpoint_every
        _check(every >= 0, f"report.fig7.base_checkpoint_every must be >= 0, got {every}")


@dataclass(frozen=True)
class ReportConfig:
    """Schema of the `report` group: a preset of runs and the paper's tables / figures over them."""

    name: str = "report"
    out_dir: Optional[str] = None  # markdown + PNGs; None: docs/results/<name>
    runs_dir: str = "data/report"  # run folders: <runs_dir>/<name>/<id>-<hash of its overrides>
    run_missing: bool = True  # False: collect finished runs only, report the rest as missing
    timeout_s: int = 0  # per run; 0: none
    parallel: int = 1  # training runs launched side by side (label runs always run alone, first)
    common: tuple[str, ...] = ()  # overrides of every run (world, device, data_root, recon preset)
    train_common: tuple[str, ...] = ()  # of every training run (model, epochs, batch)
    labels_common: tuple[str, ...] = ()  # of every label run
    runs: dict[str, RunSpec] = field(default_factory=dict)
    tab1: tuple[Row, ...] = ()  # label runs: single / multi-trip pseudo-label AP, full and observed
    tab2: tuple[Row, ...] = ()  # training runs: GT, naive and PseudoMapTrainer single / multi
    tab3: tuple[Row, ...] = ()  # training runs: the ablation chain
    tab_s1: tuple[Row, ...] = ()  # label runs: post-processing sweep (group = swept parameter)
    fig5: tuple[Row, ...] = ()  # label runs: coverage distributions
    fig7: Optional[CurveConfig] = None
    # which keyframes the label tables read (label_eval.json scores each split and "all"; a split
    # the run did not label falls back to "all"): the paper scores labels on the validation set
    # (Tab. 1, Tab. S1) and plots the coverage of the training samples (Fig. 5)
    tab1_split: str = "val"
    tab_s1_split: str = "val"
    fig5_split: str = "train"

    def __post_init__(self) -> None:
        for name in ("common", "train_common", "labels_common", "tab1", "tab2", "tab3", "tab_s1", "fig5"):
            _tuple(self, name)
        _check(bool(_ID.match(self.name)), f"report.name must be a folder name ([A-Za-z0-9_.-]), got {self.name!r}")
        for run_id in self.runs:
            _check(bool(_ID.match(run_id)), f"report.runs: run id {run_id!r} must match [A-Za-z0-9_.-]+")
        _check(self.timeout_s >= 0, f"report.timeout_s must be >= 0, got {self.timeout_s}")
        _check(self.parallel >= 1, f"report.parallel must be >= 1, got {self.parallel}")
