"""One preset -> its runs (launched when missing) -> README.md, PNGs, runs/, runs.json and preset.yaml in out_dir.

README.md holds Tab. 1, Tab. 2, Tab. 3, Tab. S1, Fig. 5 (+ its numbers), Fig. 7 (+ its
numbers), the boundary study and the claims table; every row links to the summary of the run it
reads inside out_dir: the committed summary (report.summaries_dir) where it lies there, else
runs/<id>.json (a training run's report.json, a label run's label_eval.json without its
per-group details). "What is missing" lists every run without a result with its exact command
and the preset's resume hint, and the last section lists each run's status, summary and command
line. A run that failed, is blocked by a failed dependency, was cut or deferred by the deadline,
or was not run (report.run_missing=false) shows its status in place of numbers. Seeded rows show
mean ± std over their seeds. out_dir is committed (docs/results/<preset>/), so nothing in it
names a folder of the machine that built it (mapping.report.portable) or links outside it.
"""

from __future__ import annotations

import dataclasses
import shlex
import time
from collections.abc import Callable
from pathlib import Path

from omegaconf import OmegaConf

from mapping.data.io import DataError, atomic_write_bytes, atomic_write_json, read_json
from mapping.report import figures, tables
from mapping.report.claims import tab_claims
from mapping.report.collect import read_label_eval, read_train_result
from mapping.report.config import ReportConfig
from mapping.report.portable import Portable, data_root_of
from mapping.report.runs import (
    NOT_AVAILABLE, REPO, SCRIPT_FILES, Outcome, PlannedRun, command, control_run, execute, fraction_tag, gt_only_run,
    members, plan,
)
from mapping.report.stats import mean_std
from mapping.report.summaries import read_result, read_run_record, summary_size, write_summary


def _status(o: Outcome, portable: Portable, run: PlannedRun | None = None) -> str:
    if o.status == "finished" and run is not None and not run.local:
        return "finished (summary)"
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


def _inside(path: Path | None, folder: Path) -> Path | None:
    """path relative to folder when it is an existing folder below it, else None."""
    if path is None or not path.is_dir():
        return None
    try:
        return path.absolute().relative_to(folder.absolute())
    except ValueError:
        return None


def collect(planned: dict[str, PlannedRun], outcomes: dict[str, Outcome], portable: Portable) -> tuple[dict, dict]:
    """Results of the finished runs and a status line per run."""
    results, status = {}, {}
    for run_id, run in planned.items():
        status[run_id] = _status(outcomes[run_id], portable, run)
        if not run.finished:
            continue
        where = run.result_folder
        try:
            results[run_id] = read_train_result(where) if run.script == "train" else read_label_eval(where)
        except (DataError, KeyError, ValueError) as e:
            status[run_id] = f"unreadable: {e}"
    return results, status


def _cards(planned: dict[str, PlannedRun], results: dict) -> str:
    """' Machines: <card> (n runs), ...' from the finished runs' records (run.json's card)."""
    counts: dict[str, int] = {}
    for run_id in results:
        card = read_run_record(planned[run_id].result_folder).get("card")
        if card:
            counts[card] = counts.get(card, 0) + 1
    return (" Machines: " + ", ".join(f"{c} ({n} runs)" for c, n in sorted(counts.items())) + ".") if counts else ""


def write_report(cfg: ReportConfig, planned: dict[str, PlannedRun], outcomes: dict[str, Outcome], out_dir: Path,
                 seconds: float = 0.0, runs_root: Path | None = None) -> Path:  # fmt: skip
    """README.md + figures + runs/<id>.json + runs.json into out_dir from the runs' current state."""
    out_dir.mkdir(parents=True, exist_ok=True)
    portable = Portable.of(REPO, data_root_of(cfg.common), runs_root)
    results, status = collect(planned, outcomes, portable)
    outcomes = {i: dataclasses.replace(o, message=portable.text(o.message)) for i, o in outcomes.items()}
    summaries = {}
    for run_id in results:
        run = planned[run_id]
        committed = _inside(run.summary, out_dir)  # the committed summary, when it lies in the report: no copy
        if committed is not None:
            summaries[run_id] = committed
        elif run.local:
            summaries[run_id] = Path(SUMMARY_DIR) / f"{run_id}.json"
            atomic_write_json(out_dir / summaries[run_id], run_summary(run, portable))
    runs = tables.Runs(summaries, status, results, members(cfg))
    done = sum(1 for i in planned if i in results)
    md = [f"# Reproduction report `{cfg.name}`", "",
          f"{done} of {len(planned)} runs finished; built in {seconds / 60:.1f} min. AP in %, Chamfer AP at "
          "0.5 / 1.0 / 1.5 m (mapping.eval.chamfer_ap), on the synthetic world. Each row links to the summary "
          f"of the run it reads (its report.json or label_eval.json: `{SUMMARY_DIR}/<run>.json` or the committed "
          "summary folder); the last section gives every run's command, run in the repository root "
          "(`$PMT_DATA_ROOT`: the data root, `$REPORT_RUNS_DIR`: report.runs_dir, where they lie outside it). "
          "Preset: `preset.yaml`." + _cards(planned, results), ""]  # fmt: skip
    if cfg.intro:
        md += [cfg.intro.strip(), ""]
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
    if cfg.tab_boundary:
        md += ["## Boundaries: AP and drawn length (validation split)", "",
               "Lengths are means per validation sample (m): predictions scoring >= 0.3, the GT over the full range "
               "and inside the observed mask, the pseudo-labels (mapping.eval.lengths).", "",
               tables.tab_boundary(cfg.tab_boundary, runs), ""]  # fmt: skip
    if cfg.claims:
        md += ["## Claims", "", CLAIMS_RULE, "", tab_claims(cfg.claims, runs, cfg.tab1_split, cfg.fig5_split), ""]
    commands = {i: _command_text(r, planned, portable) for i, r in planned.items()}
    md += _missing_section(cfg, planned, outcomes, commands)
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


CLAIMS_RULE = (
    "Each claim is a paired difference over the seeds both rows finished (same seed: same initialisation and "
    "data order), in AP points. Verdict: **holds** when the one-sided 95 % lower bound mean - t se of the "
    "difference is above 0 (se = std / sqrt(n), t the Student quantile with n - 1 degrees of freedom: a paired "
    "one-sided t-test at 5 %), **fails** when the upper bound mean + t se is below 0, **inconclusive** "
    "otherwise or with fewer than 2 seeds. Label runs are deterministic: one difference (n = 1), its sign decides."
)


def _missing_section(cfg: ReportConfig, planned: dict[str, PlannedRun], outcomes: dict[str, Outcome],
                     commands: dict[str, str]) -> list[str]:  # fmt: skip
    missing = [i for i, o in outcomes.items() if o.status in NOT_AVAILABLE]
    if not missing:
        return []
    lines = ["## What is missing", "",
             f"{len(missing)} of {len(planned)} runs have no result yet."
             + (f" To resume: {cfg.resume_hint}" if cfg.resume_hint else ""), "",
             "| run | status | command |", "|---|---|---|"]  # fmt: skip
    for i in missing:
        cmd = commands[i].replace("|", "\\|")
        lines.append(f"| {i} | {outcomes[i].status}: {outcomes[i].message.replace('|', '/')} | `{cmd}` |")
    return lines + [""]


def _curve_section(cfg: ReportConfig, runs: tables.Runs, out_dir: Path) -> list[str]:
    curve = cfg.fig7
    points = [(f, f"semisup_f{fraction_tag(f)}", gt_only_run(cfg, f)) for f in curve.fractions]

    def stat(run_id: str) -> tuple[float | None, float | None]:  # mean and std over seeds (None: no run)
        rs = runs.trains(run_id)
        if not rs:
            return None, None
        m, sd, _ = mean_std([r.full.mean for r in rs])
        return m, sd

    controls = [control_run(f) for f in curve.fractions] if curve.equal_steps_control else None
    gt, semi = [stat(p[2]) for p in points], [stat(p[1]) for p in points]
    ctl = [stat(c) for c in controls] if controls else None
    figures.semisup_figure([p[0] for p in points], [g[0] for g in gt], [x[0] for x in semi], stat(curve.pretrain)[0],
                           out_dir / "fig7_semisup.png", [c[0] for c in ctl] if ctl else None,
                           std=([g[1] for g in gt], [x[1] for x in semi], [c[1] for c in ctl] if ctl else None))  # fmt: skip
    how = (f"epochs = round({curve.base_epochs} / fraction) (about equal optimiser steps)" if curve.scale_epochs
           else "the same epochs at every fraction")  # fmt: skip
    control = (" The equal-steps GT-only runs also train the pre-training run's optimiser steps "
               "(train.extend_by_steps_of), so they match pre-training + fine-tuning in steps." if controls else "")
    seeds = " Seeded points: mean ± std over seeds (error bars), gains paired by seed." if runs.seeded(points[0][1]) else ""
    return ["## Fig. 7: semi-supervised training", "",
            f"Pre-trained run: `{curve.pretrain}`; fine-tuning and GT-only runs train on the GT of whole "
            f"training trips (data.gt_fraction, nested subsets), {how}.{control}{seeds}", "",
            "![Fig. 7](fig7_semisup.png)", "", tables.tab_curve(points, curve.pretrain, runs, controls), ""]  # fmt: skip


def missing_stores(planned: dict[str, PlannedRun], data_root: str | None) -> dict[str, str]:
    """Label runs finished elsewhere (a summary) whose store is not under this data root: run id -> why.
    Their dependants would each build the store again, side by side; they wait for its archive instead."""
    out = {}
    for run_id, run in planned.items():
        if run.script != "labels" or run.local or not run.finished or data_root is None:
            continue
        store = str(read_result(run.result_folder, "label_eval.json").get("store", ""))
        path = Path(store.replace("<data_root>", str(Path(data_root).absolute()), 1))
        if not (path / "index.json").is_file():
            out[run_id] = f"its label store {path.name} is not under {data_root}: unpack its archive (.bench/)"
    return out


def _data_root(cfg: ReportConfig) -> str | None:
    """The data_root= of the preset's common overrides (summaries write paths under it relative to it)."""
    return data_root_of(cfg.common)


def build_report(cfg: ReportConfig, runs_root: str | Path, out_dir: str | Path,
                 log: Callable[[str], None] = print, repo: str | Path = REPO) -> Path:  # fmt: skip
    """Plan the preset's runs, launch the missing ones (cfg.run_missing, within cfg.deadline_s), copy every
    finished run's summary into cfg.summaries_dir, write the report; its README path."""
    t0 = time.perf_counter()
    planned = plan(cfg, runs_root, repo)
    log(f"[report] {cfg.name}: {len(planned)} runs, {sum(r.finished for r in planned.values())} finished "
        f"({sum(r.local for r in planned.values())} here), under {Path(runs_root) / cfg.name}")  # fmt: skip

    def summarise(run_id: str) -> None:
        run = planned[run_id]
        if run.summary is not None:
            write_summary(run.folder, run.script, run.summary, _data_root(cfg), Path(repo))

    outcomes = execute(planned, cfg.run_missing, cfg.timeout_s, log, cfg.parallel, deadline_s=cfg.deadline_s,
                       on_finish=summarise, unavailable=missing_stores(planned, _data_root(cfg)))  # fmt: skip
    path = write_report(cfg, planned, outcomes, Path(out_dir), time.perf_counter() - t0, Path(runs_root))
    bad = {i: o for i, o in outcomes.items() if o.status in NOT_AVAILABLE}
    for i, o in bad.items():
        log(f"[report] {i}: {o.status}: {o.message}")
    if cfg.summaries_dir:
        where = Path(repo) / cfg.summaries_dir
        log(f"[report] summaries: {where} ({summary_size(where) / 2**20:.2f} MiB: they travel with every GPU call)")
    log(f"[report] wrote {path} ({len(planned) - len(bad)} of {len(planned)} runs available) "
        f"in {time.perf_counter() - t0:.0f} s")  # fmt: skip
    return path
