"""One preset -> its runs (launched when missing) -> README.md, PNGs, runs/, runs.json and preset.yaml in out_dir.

README.md holds Tab. 1, Tab. 2, Tab. 3, Tab. S1, Fig. 5 (+ its numbers) and Fig. 7 (+ its
numbers); every row links to the summary of the run it reads, runs/<id>.json inside out_dir
(a training run's report.json, a label run's label_eval.json without its per-group details),
and the last section lists each run's status, summary and exact command line. A run that
failed, is blocked by a failed dependency or was not run (report.run_missing=false) shows its
status in place of numbers. out_dir is committed (docs/results/<preset>/), so nothing in it
names a folder of the machine that built it (mapping.report.portable) or links outside it.
"""

from __future__ import annotations

import dataclasses
import shlex
import time
from collections.abc import Callable
from pathlib import Path

from omegaconf import OmegaConf

from mapping.data.io import DataError, atomic_write_bytes, atomic_write_json
from mapping.data.io import read_json
from mapping.report import figures, tables
from mapping.report.collect import read_label_eval, read_train_result
from mapping.report.config import ReportConfig
from mapping.report.portable import Portable, data_root_of
from mapping.report.runs import (
    REPO, SCRIPT_FILES, Outcome, PlannedRun, command, control_run, execute, fraction_tag, gt_only_run, plan,
)


def _status(o: Outcome, portable: Portable) -> str:
    done = {"finished": "finished (found)", "ran": f"ran ({o.seconds:.0f} s)"}
    return done.get(o.status, portable.text(f"{o.status}: {o.message}"))


def _command_text(run: PlannedRun, planned: dict[str, PlannedRun], portable: Portable) -> str:
    try:
        cmd = command(run, planned, python="python")
    except (ValueError, DataError, KeyError):  # a {store:ID} whose label run is not finished
        cmd = ["python", SCRIPT_FILES[run.script], *run.overrides, *run.folder_overrides()]
    return portable.text(shlex.join(cmd))


SUMMARY_DIR = "runs"  # out_dir/runs/<id>.json
_LABEL_FIELDS = ("version", "store", "ap", "overrides")


def run_summary(run: PlannedRun, portable: Portable) -> dict:
    """What a committed report keeps of a finished run: its report.json (training) or its label_eval.json
    with only the AP, the coverage and split of each keyframe and the total time (labels), paths rewritten."""
    record = read_json(run.done_file)
    if run.script == "labels":
        keyframes = {t: {"split": k.get("split"), "coverage": k.get("coverage")} for t, k in record["keyframes"].items()}
        total = {"total_s": record.get("timings", {}).get("total_s", 0.0)}
        record = {**{k: record[k] for k in _LABEL_FIELDS if k in record}, "keyframes": keyframes, "timings": total}
    return portable.value(record)


def collect(planned: dict[str, PlannedRun], outcomes: dict[str, Outcome], portable: Portable) -> tuple[dict, dict]:
    """Results of the finished runs and a status line per run."""
    results, status = {}, {}
    for run_id, run in planned.items():
        status[run_id] = _status(outcomes[run_id], portable)
        if not run.finished:
            continue
        try:
            results[run_id] = read_train_result(run.folder) if run.script == "train" else read_label_eval(run.folder)
        except (DataError, KeyError, ValueError) as e:
            status[run_id] = f"unreadable: {e}"
    return results, status


def write_report(cfg: ReportConfig, planned: dict[str, PlannedRun], outcomes: dict[str, Outcome], out_dir: Path,
                 seconds: float = 0.0, runs_root: Path | None = None) -> Path:  # fmt: skip
    """README.md + figures + runs/<id>.json + runs.json into out_dir from the runs' current state."""
    out_dir.mkdir(parents=True, exist_ok=True)
    portable = Portable.of(REPO, data_root_of(cfg.common), runs_root)
    results, status = collect(planned, outcomes, portable)
    summaries = {}
    for run_id in results:
        summaries[run_id] = Path(SUMMARY_DIR) / f"{run_id}.json"
        atomic_write_json(out_dir / summaries[run_id], run_summary(planned[run_id], portable))
    runs = tables.Runs(summaries, status, results)
    done = sum(1 for i in planned if i in results)
    md = [f"# Reproduction report `{cfg.name}`", "",
          f"{done} of {len(planned)} runs finished; built in {seconds / 60:.1f} min. AP in %, Chamfer AP at "
          "0.5 / 1.0 / 1.5 m (mapping.eval.chamfer_ap), on the synthetic world. Each row links to the summary "
          f"of the run it reads (`{SUMMARY_DIR}/<run>.json`: its report.json or label_eval.json); the last section "
          "gives every run's command, run in the repository root (`$PMT_DATA_ROOT`: the data root, "
          "`$REPORT_RUNS_DIR`: report.runs_dir, where they lie outside it). Preset: `preset.yaml`.", ""]  # fmt: skip
    if cfg.tab1:
        md += ["## Tab. 1: pseudo-labels vs GT", "", tables.tab1(cfg.tab1, runs, cfg.tab1_split), ""]
    if cfg.tab2:
        md += ["## Tab. 2: online mapping (validation split, full GT)", "",
               tables.tab_train(cfg.tab2, runs, "Training labels / method"), ""]  # fmt: skip
    if cfg.tab3:
        md += ["## Tab. 3: ablation on single-trip pseudo-labels", "",
               tables.tab_train(cfg.tab3, runs, "Training configuration"), ""]  # fmt: skip
    if cfg.tab_s1:
        md += ["## Tab. S1: post-processing parameters (single-trip labels, observed area)", "",
               tables.tab_s1(cfg.tab_s1, runs, cfg.tab_s1_split), ""]  # fmt: skip
    if cfg.fig5:
        curves = []
        for row in cfg.fig5:
            r = runs.labels(row.run)
            curves.append((row.label, r.coverages(r.pick(cfg.fig5_split)) if r else []))
        figures.coverage_figure(curves, out_dir / "fig5_coverage.png")
        md += ["## Fig. 5: BEV coverage", "", "![Fig. 5](fig5_coverage.png)", "",
               tables.tab_coverage(cfg.fig5, runs, cfg.fig5_split), ""]  # fmt: skip
    if cfg.fig7 is not None:
        md += _curve_section(cfg, runs, out_dir)
    commands = {i: _command_text(r, planned, portable) for i, r in planned.items()}
    md += ["## Runs", "", tables.tab_runs(planned, runs, commands), ""]
    atomic_write_bytes(out_dir / "README.md", "\n".join(md).encode())
    atomic_write_json(out_dir / "runs.json", {
        i: {"script": r.script, "folder": portable.text(str(r.folder)), "status": status[i],
            "overrides": portable.value(list(r.overrides)), "command": commands[i], "seconds": outcomes[i].seconds,
            "summary": summaries[i].as_posix() if i in summaries else None}
        for i, r in planned.items()
    })  # fmt: skip
    preset = OmegaConf.to_yaml(OmegaConf.structured(dataclasses.asdict(cfg)))
    atomic_write_bytes(out_dir / "preset.yaml", portable.text(preset).encode())
    return out_dir / "README.md"


def _curve_section(cfg: ReportConfig, runs: tables.Runs, out_dir: Path) -> list[str]:
    curve = cfg.fig7
    points = [(f, f"semisup_f{fraction_tag(f)}", gt_only_run(cfg, f)) for f in curve.fractions]

    def mean(run_id: str) -> float | None:
        r = runs.train(run_id)
        return r.full.mean if r else None

    controls = [control_run(f) for f in curve.fractions] if curve.equal_steps_control else None
    figures.semisup_figure([p[0] for p in points], [mean(p[2]) for p in points], [mean(p[1]) for p in points],
                           mean(curve.pretrain), out_dir / "fig7_semisup.png",
                           [mean(c) for c in controls] if controls else None)  # fmt: skip
    how = (f"epochs = round({curve.base_epochs} / fraction) (about equal optimiser steps)" if curve.scale_epochs
           else "the same epochs at every fraction")  # fmt: skip
    control = (" The equal-steps GT-only runs also train the pre-training run's optimiser steps "
               "(train.extend_by_steps_of), so they match pre-training + fine-tuning in steps." if controls else "")
    return ["## Fig. 7: semi-supervised training", "",
            f"Pre-trained run: `{curve.pretrain}`; fine-tuning and GT-only runs train on the GT of whole "
            f"training trips (data.gt_fraction, nested subsets), {how}.{control}", "",
            "![Fig. 7](fig7_semisup.png)", "", tables.tab_curve(points, curve.pretrain, runs, controls), ""]  # fmt: skip


def build_report(cfg: ReportConfig, runs_root: str | Path, out_dir: str | Path,
                 log: Callable[[str], None] = print) -> Path:  # fmt: skip
    """Plan the preset's runs, launch the missing ones (cfg.run_missing), write the report; its README path."""
    t0 = time.perf_counter()
    planned = plan(cfg, runs_root)
    log(f"[report] {cfg.name}: {len(planned)} runs, {sum(r.finished for r in planned.values())} finished, "
        f"under {Path(runs_root) / cfg.name}")  # fmt: skip
    outcomes = execute(planned, cfg.run_missing, cfg.timeout_s, log, cfg.parallel)
    path = write_report(cfg, planned, outcomes, Path(out_dir), time.perf_counter() - t0, Path(runs_root))
    bad = {i: o for i, o in outcomes.items() if o.status in ("failed", "blocked", "missing")}
    for i, o in bad.items():
        log(f"[report] {i}: {o.status}: {o.message}")
    log(f"[report] wrote {path} ({len(planned) - len(bad)} of {len(planned)} runs available) "
        f"in {time.perf_counter() - t0:.0f} s")  # fmt: skip
    return path

