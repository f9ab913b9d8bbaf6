"""Runs of a report preset: planning, folders keyed by their overrides, launching the entry scripts.

A run is one call of scripts/train.py or scripts/make_pseudolabels.py with explicit Hydra
overrides: the preset's `common`, then `train_common` / `labels_common`, then the run's
own. Its folder is <runs_dir>/<preset>/<id>-<hash>, the hash taken over the script and
the overrides (with `{run:ID}` / `{store:ID}` standing for the referenced run's folder),
so a changed preset lands in a new folder and a finished run is never mistaken for one of
another config (data_root is left out of the key: a moved data root keeps its runs); a run
spec with an explicit `folder` (a run made outside the report) is read from there. In the folder:
- train: the run's train.log_dir (report.json, report.md, checkpoints/, tb/), hydra/
  (Hydra's .hydra/config.yaml and overrides.yaml), run.log;
- labels: the run's Hydra run dir (label_eval.json, .hydra/), run.log.
run.json beside them records the command, its return code and seconds.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from mapping.data.io import atomic_write_json, config_hash, read_json
from mapping.report.config import ReportConfig, RunSpec

REPO = Path(__file__).resolve().parents[2]
SCRIPT_FILES = {"train": "scripts/train.py", "labels": "scripts/make_pseudolabels.py"}
DONE_FILES = {"train": "report.json", "labels": "label_eval.json"}  # a finished run's result
_REF = re.compile(r"\{(run|store):([A-Za-z0-9_.-]+)\}")


@dataclass(frozen=True)
class PlannedRun:
    """A run of the preset with its final overrides (references still as `{run:ID}` / `{store:ID}`)."""

    id: str
    script: str
    overrides: tuple[str, ...]
    folder: Path
    deps: tuple[str, ...]  # ids this run's overrides refer to

    @property
    def done_file(self) -> Path:
        return self.folder / DONE_FILES[self.script]

    @property
    def finished(self) -> bool:
        return self.done_file.is_file()

    def folder_overrides(self) -> list[str]:
        if self.script == "train":
            return [f"train.log_dir={self.folder}", f"hydra.run.dir={self.folder / 'hydra'}"]
        return [f"hydra.run.dir={self.folder}"]


def fraction_tag(f: float) -> str:
    return f"{f:g}"


def curve_runs(cfg: ReportConfig) -> dict[str, RunSpec]:
    """Fig. 7's generated runs: semisup_f<f> (from the pre-training run) and gt_f<f> per fraction,
    and gt_steps_f<f> with equal_steps_control."""
    curve = cfg.fig7
    if curve is None:
        return {}
    out = {}
    for f in curve.fractions:
        epochs = []
        if curve.scale_epochs:
            epochs.append(f"train.epochs={max(1, round(curve.base_epochs / f))}")
            if curve.base_checkpoint_every:  # about as many checkpoint files as the full-set run writes
                epochs.append(f"train.checkpoint_every={max(1, round(curve.base_checkpoint_every / f))}")
        frac = f"data.gt_fraction={fraction_tag(f)}"
        init = f"train.init_from={{run:{curve.pretrain}}}/checkpoints/last.pt"
        out[f"semisup_f{fraction_tag(f)}"] = RunSpec("train", (*curve.semisup, frac, init, *epochs))
        if not (f == 1.0 and curve.gt_full_run):
            out[f"gt_f{fraction_tag(f)}"] = RunSpec("train", (*curve.gt_only, frac, *epochs))
        if curve.equal_steps_control:
            extend = f"train.extend_by_steps_of={{run:{curve.pretrain}}}/checkpoints/last.pt"
            out[control_run(f)] = RunSpec("train", (*curve.gt_only, frac, *epochs, extend))
    return out


def control_run(f: float) -> str:
    """Fig. 7's equal-total-steps GT-only run at fraction f (report.fig7.equal_steps_control)."""
    return f"gt_steps_f{fraction_tag(f)}"


def gt_only_run(cfg: ReportConfig, f: float) -> str:
    curve = cfg.fig7
    return curve.gt_full_run if (f == 1.0 and curve.gt_full_run) else f"gt_f{fraction_tag(f)}"


def referenced_runs(cfg: ReportConfig) -> list[tuple[str, str]]:
    """(run id, the script its reader needs: 'train' / 'labels') for every table row and figure point."""
    need = [(row.run, script) for rows, script in ((cfg.tab1, "labels"), (cfg.tab_s1, "labels"), (cfg.fig5, "labels"),
                                                   (cfg.tab2, "train"), (cfg.tab3, "train")) for row in rows]  # fmt: skip
    if cfg.fig7 is not None:
        need.append((cfg.fig7.pretrain, "train"))
        for f in cfg.fig7.fractions:
            need += [(f"semisup_f{fraction_tag(f)}", "train"), (gt_only_run(cfg, f), "train")]
            if cfg.fig7.equal_steps_control:
                need.append((control_run(f), "train"))
    return need


def _order(specs: dict[str, RunSpec]) -> list[str]:
    """Run ids with every run after the runs it refers to (labels runs first where free)."""
    deps = {i: sorted({m.group(2) for o in s.overrides for m in _REF.finditer(o)}) for i, s in specs.items()}
    for i, ds in deps.items():
        unknown = [d for d in ds if d not in specs]
        if unknown:
            raise ValueError(f"report.runs.{i}: refers to unknown run(s) {unknown}")
    out: list[str] = []
    state: dict[str, int] = {}

    def visit(i: str, path: tuple[str, ...]) -> None:
        if state.get(i) == 2:
            return
        if state.get(i) == 1:
            raise ValueError(f"report.runs: circular references {' -> '.join((*path, i))}")
        state[i] = 1
        for d in deps[i]:
            visit(d, (*path, i))
        state[i] = 2
        out.append(i)

    for i in sorted(specs, key=lambda i: (specs[i].script != "labels", list(specs).index(i))):
        visit(i, ())
    return out


def plan(cfg: ReportConfig, runs_root: str | Path) -> dict[str, PlannedRun]:
    """Every run of the preset in execution order, with its folder under runs_root/<preset name>."""
    generated = curve_runs(cfg)
    clash = sorted(set(generated) & set(cfg.runs))
    if clash:
        raise ValueError(f"report.runs: {clash} clash with the ids of Fig. 7's generated runs (report.fig7)")
    specs = {**dict(cfg.runs), **generated}
    for run_id, script in referenced_runs(cfg):
        if run_id not in specs:
            raise ValueError(f"report: a table or figure reads run {run_id!r}, which report.runs does not define")
        if specs[run_id].script != script:
            raise ValueError(f"report: run {run_id!r} is a {specs[run_id].script} run; its reader needs a {script} run")
    base = Path(runs_root) / cfg.name
    planned: dict[str, PlannedRun] = {}
    for run_id in _order(specs):
        spec = specs[run_id]
        common = cfg.train_common if spec.script == "train" else cfg.labels_common
        overrides = (*cfg.common, *common, *spec.overrides)
        # the key leaves out where data lives (data_root) so that a moved data root keeps its runs
        keyed = [_REF.sub(lambda m: f"{{{m.group(1)}:{planned[m.group(2)].folder.name}}}", o)
                 for o in overrides if not o.startswith("data_root=")]  # fmt: skip
        digest = config_hash({"script": spec.script, "overrides": keyed}, length=8)
        refs = [m.groups() for o in overrides for m in _REF.finditer(o)]
        for kind, d in refs:
            if kind == "store" and specs[d].script != "labels":
                raise ValueError(f"report.runs.{run_id}: {{store:{d}}} needs a labels run, {d} is a train run")
        deps = tuple(sorted({d for _, d in refs}))
        folder = Path(spec.folder) if spec.folder else base / f"{run_id}-{digest}"
        planned[run_id] = PlannedRun(run_id, spec.script, overrides, folder, deps)
    return planned


def resolve_overrides(run: PlannedRun, planned: dict[str, PlannedRun]) -> list[str]:
    """The run's overrides with references replaced: {run:ID} -> folder, {store:ID} -> label store root."""

    def sub(m: re.Match) -> str:
        dep = planned[m.group(2)]
        if m.group(1) == "run":
            return str(dep.folder)
        if not dep.finished:
            raise ValueError(f"run {run.id}: {m.group(0)} needs the finished label run {dep.folder}")
        record = read_json(dep.done_file)
        store = record.get("store") if isinstance(record, dict) else None
        if not isinstance(store, str):
            raise ValueError(f"run {run.id}: {dep.done_file} has no 'store' (the label store path) for {m.group(0)}")
        return store

    return [_REF.sub(sub, o) for o in run.overrides]


@dataclass(frozen=True)
class Outcome:
    id: str
    status: str  # finished (found) | ran | failed | blocked | missing (not run: run_missing off)
    seconds: float = 0.0
    message: str = ""


def command(run: PlannedRun, planned: dict[str, PlannedRun], python: str = sys.executable) -> list[str]:
    return [python, SCRIPT_FILES[run.script], *resolve_overrides(run, planned), *run.folder_overrides()]


def launch(run: PlannedRun, planned: dict[str, PlannedRun], timeout_s: int = 0, python: str = sys.executable) -> Outcome:
    """Run the script in the repository root; stdout + stderr to <folder>/run.log; record run.json."""
    cmd = command(run, planned, python)
    run.folder.mkdir(parents=True, exist_ok=True)
    record = {"id": run.id, "script": run.script, "overrides": list(run.overrides), "command": cmd}
    atomic_write_json(run.folder / "run.json", {**record, "status": "running"})
    t0 = time.perf_counter()
    with open(run.folder / "run.log", "ab") as logf:
        try:
            rc = subprocess.run(cmd, cwd=REPO, stdout=logf, stderr=subprocess.STDOUT, timeout=timeout_s or None).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    seconds = time.perf_counter() - t0
    ok = rc == 0 and run.finished
    atomic_write_json(run.folder / "run.json", {**record, "returncode": rc, "seconds": seconds,
                                                "status": "finished" if ok else "failed"})  # fmt: skip
    if ok:
        return Outcome(run.id, "ran", seconds)
    why = f"exit {rc}" if rc != 0 else f"exit 0 but no {run.done_file.name}"
    error = _last_error(run.folder / "run.log")
    return Outcome(run.id, "failed", seconds, f"{why}{f' ({error})' if error else ''}; log: {run.folder / 'run.log'}")


_ERROR_LINE = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception): .+")


def _last_error(log_path: Path, tail_bytes: int = 65536) -> str:
    """The last 'SomeError: message' line of a run's log (a Python traceback's summary), or ''."""
    try:
        with open(log_path, "rb") as f:
            f.seek(max(0, f.seek(0, 2) - tail_bytes))
            lines = f.read().decode("utf-8", "replace").splitlines()
    except OSError:
        return ""
    hits = [ln.strip() for ln in lines if _ERROR_LINE.match(ln.strip())]
    return hits[-1][:300] if hits else ""


def execute(
    planned: dict[str, PlannedRun], run_missing: bool, timeout_s: int = 0, log=print, parallel: int = 1, launcher=launch
) -> dict[str, Outcome]:
    """Launch the unfinished runs (when run_missing); runs after a failed dependency are blocked.

    Up to `parallel` training runs go side by side (one GPU shared by small models: the tiny
    model's step is host-bound, so runs in parallel add throughput). A label run runs alone,
    and a training run starts only after every label run before it in the plan has ended: a
    label run fills the reconstruction / label caches that later runs (and `data.label_store:
    auto`) reuse, and two processes must not build the same cache at once. Runs start in
    plan order as they become free, so `parallel: 1` is the plain sequence.
    """
    if parallel < 1:
        raise ValueError(f"report.parallel must be >= 1, got {parallel}")
    order = list(planned)
    out: dict[str, Outcome] = {}
    running: dict[Future, str] = {}

    def startable(run_id: str) -> bool:  # its dependencies have ended (checked by the caller)
        run = planned[run_id]
        busy = [planned[r].script for r in running.values()]
        if run.script == "labels":
            return not busy
        earlier = order[: order.index(run_id)]
        labels_left = any(planned[r].script == "labels" and r not in out for r in earlier)
        return "labels" not in busy and not labels_left and len(busy) < parallel

    with ThreadPoolExecutor(max_workers=parallel) as pool:
        while len(out) < len(order):
            for run_id in [r for r in order if r not in out and r not in running.values()]:
                run = planned[run_id]
                if any(d not in out for d in run.deps):
                    continue
                bad = [d for d in run.deps if out[d].status in ("failed", "blocked", "missing")]
                if run.finished:
                    out[run_id] = Outcome(run_id, "finished")
                elif bad:
                    out[run_id] = Outcome(run_id, "blocked", message=f"needs {', '.join(bad)}")
                elif not run_missing:
                    out[run_id] = Outcome(run_id, "missing", message=f"no {run.done_file}")
                elif startable(run_id):
                    log(f"[report] running {run_id}: {' '.join(command(run, planned))}")
                    running[pool.submit(launcher, run, planned, timeout_s)] = run_id
            if not running:
                if len(out) < len(order):  # unreachable for a plan in dependency order
                    raise RuntimeError(f"report: no run can start; left: {[r for r in order if r not in out]}")
                break
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                o = out[running.pop(fut)] = fut.result()
                log(f"[report] {o.id}: {o.status} in {o.seconds:.0f} s {o.message}".rstrip())
    return {r: out[r] for r in order}
