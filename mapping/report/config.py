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
    # training runs: one run per seed (id <id>_s<seed>, override seed=<seed>); None: report.seeds; () / [] with
    # report.seeds empty: a single run under its own id
    seeds: Optional[tuple[int, ...]] = None
    # label runs: processes that share the run's reconstruction groups (labels.shard / num_shards), side by side
    shards: int = 1
    estimate_s: float = 0.0  # expected wall clock with report.parallel runs side by side (0: unknown); see deadline_s
    tier: int = 0  # runs plan by tier, then in preset order (label runs first within a tier; dependencies first)
    # runs this one waits for without referring to them (a pseudo-label run after the label run that builds its
    # store, so that a deferred or cut label run defers it instead of letting it build the store itself)
    after: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        _tuple(self, "overrides")
        _tuple(self, "after")
        if self.seeds is not None:
            _tuple(self, "seeds")
        _check(self.script in SCRIPTS, f"report.runs.*.script must be one of {SCRIPTS}, got {self.script!r}")
        _check(self.shards >= 1, f"report.runs.*.shards must be >= 1, got {self.shards}")
        _check(self.shards == 1 or self.script == "labels", "report.runs.*.shards applies to label runs only")
        _check(self.estimate_s >= 0, f"report.runs.*.estimate_s must be >= 0, got {self.estimate_s}")


@dataclass
class Row:
    """A table row (or figure curve) and the run it reads; group: a column group of Tab. S1."""

    label: str = ""
    run: str = ""
    group: str = ""

    def __post_init__(self) -> None:
        _check(bool(self.label) and bool(self.run), f"report rows need a label and a run, got {self!r}")


METRICS = ("full", "observed")
CLAIM_CLASSES = ("mean", "ped_crossing", "divider", "boundary")


@dataclass
class Claim:
    """One of the paper's claims, tested as a paired difference across seeds (mapping.report.stats).

    difference per seed = metric(run) - metric(baseline), or metric(run) - threshold without a
    baseline (a level the claim asks for, e.g. GT >= 60 %); the claim says this is > 0.
    Label runs (no seeds) give one difference.
    """

    label: str = ""
    run: str = ""
    baseline: Optional[str] = None
    threshold: Optional[float] = None  # in [0, 1], with no baseline
    metric: str = "full"  # full | observed (label runs: that area's AP over report.tab1_split)
    cls: str = "mean"  # mean (mAP) or a class's AP; "coverage": mean coverage m (label runs, report.fig5_split)
    paper: str = ""  # the paper's number(s), as text (e.g. "8.2 vs 6.7 (+1.5)")

    def __post_init__(self) -> None:
        _check(bool(self.label) and bool(self.run), f"report.claims need a label and a run, got {self!r}")
        _check((self.baseline is None) != (self.threshold is None),
               f"report.claims {self.label!r}: give either a baseline run or a threshold")  # fmt: skip
        _check(self.metric in METRICS, f"report.claims {self.label!r}: metric must be one of {METRICS}")
        _check(self.cls in (*CLAIM_CLASSES, "coverage"), f"report.claims {self.label!r}: cls must be one of "
               f"{(*CLAIM_CLASSES, 'coverage')}, got {self.cls!r}")  # fmt: skip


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
    seeds: Optional[tuple[int, ...]] = None  # None: report.seeds (each seed fine-tunes that seed's pre-training)
    estimate_s: float = 0.0  # expected wall clock of one fine-tuning / GT-only run (report.deadline_s)
    control_estimate_s: float = 0.0  # ... of one equal-steps control run
    tier: int = 0  # plan tier of the generated runs (RunSpec.tier)

    def __post_init__(self) -> None:
        if self.seeds is not None:
            _tuple(self, "seeds")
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
    tab_boundary: tuple[Row, ...] = ()  # training runs: the boundary study (AP + predicted / GT / label lengths)
    claims: tuple[Claim, ...] = ()  # the claims table: paired differences across seeds and a verdict
    seeds: tuple[int, ...] = ()  # seeds of every training run whose spec leaves them unset
    # Spread of the report over several GPU sessions: a finished run's summary (compact report.json /
    # label_eval.json, run.json) is copied to <summaries_dir>/<run folder name>/, relative to the repository
    # root; a run whose folder is gone but whose summary is there counts as finished (tables read the summary).
    summaries_dir: Optional[str] = None
    # Wall-clock budget of one report call in seconds (0: none): a run starts only when its estimate_s x
    # estimate_scale still fits; runs still going at the deadline are stopped (training resumes from its
    # last epoch checkpoint, labels from their finished groups) and reported as "cut".
    deadline_s: int = 0
    estimate_scale: float = 1.0
    resume_hint: str = ""  # how to finish the missing runs (e.g. a gpu_session.sh phase), printed with each
    intro: str = ""  # markdown the report's README starts with (what the preset is, how to run it)
    # overrides of the label runs and of every run that depends on one (trained on its labels, or on a model
    # trained on them): a label condition of a preset that composes another (e.g. the realistic segmenter of
    # issue #17), leaving the runs that never see labels (GT) with the other preset's folders and summaries.
    # A switch that changes the GT itself (annotation conventions) belongs in `common`.
    label_variant: tuple[str, ...] = ()
    label_variant_required: bool = False  # planning refuses an empty label_variant (a preset waiting for its values)
    exclude: tuple[str, ...] = ()  # run ids of `runs` not planned (a preset composing another drops some of its runs)
    # which keyframes the label tables read (label_eval.json scores each split and "all"; a split
    # the run did not label falls back to "all"): the paper scores labels on the validation set
    # (Tab. 1, Tab. S1) and plots the coverage of the training samples (Fig. 5)
    tab1_split: str = "val"
    tab_s1_split: str = "val"
    fig5_split: str = "train"

    def __post_init__(self) -> None:
        for name in ("common", "train_common", "labels_common", "tab1", "tab2", "tab3", "tab_s1", "fig5",
                     "tab_boundary", "claims", "seeds", "label_variant", "exclude"):
            _tuple(self, name)
        _check(bool(_ID.match(self.name)), f"report.name must be a folder name ([A-Za-z0-9_.-]), got {self.name!r}")
        for run_id in self.runs:
            _check(bool(_ID.match(run_id)), f"report.runs: run id {run_id!r} must match [A-Za-z0-9_.-]+")
        _check(self.timeout_s >= 0, f"report.timeout_s must be >= 0, got {self.timeout_s}")
        _check(self.parallel >= 1, f"report.parallel must be >= 1, got {self.parallel}")
        _check(self.deadline_s >= 0, f"report.deadline_s must be >= 0, got {self.deadline_s}")
        _check(self.estimate_scale > 0, f"report.estimate_scale must be > 0, got {self.estimate_scale}")
        _check(len(set(self.seeds)) == len(self.seeds), f"report.seeds repeat: {self.seeds}")


def register_report_app() -> None:
    """The `report_app` root config of scripts/report.py and scripts/report_session.py: a report preset and data_root."""
    from hydra.core.config_store import ConfigStore  # noqa: PLC0415

    from mapping.configs import register_configs  # noqa: PLC0415

    register_configs()
    ConfigStore.instance().store(
        name="report_app",
        node={
            "defaults": [{"report": "cpu_smoke"}, "_self_"],
            "data_root": "${oc.env:PMT_DATA_ROOT,data}",  # relative to the working directory, as scripts/train.py
            "hydra": {"job": {"chdir": False},
                      "run": {"dir": "${report.runs_dir}/${report.name}/hydra/${now:%Y%m%d-%H%M%S}"}},
        },
    )
