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

Runs are launched in spawned worker processes that call the library entry points
(mapping.report.worker: mapping.train.api.train, mapping.labels.api.make_labels); the script
command recorded beside each run is the equivalent command line. Seeds: a training run spec
with seeds (or the preset's report.seeds) becomes one run per seed, <id>_s<seed> with the
override seed=<seed>; a reference {run:ID} from a seeded run to a seeded ID means the same
seed's run. Summaries (report.summaries_dir) keep a finished run's compact result in the
repository, so that a run whose folder is gone (another machine) still counts as finished.
"""

from __future__ import annotations

import functools
import os
import platform
import re
import subprocess
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional

from mapping.data.io import atomic_write_json, config_hash, read_json
from mapping.report.config import ReportConfig, RunSpec
from mapping.report.summaries import has_result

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
    base: str = ""  # the spec id it comes from (tables and claims name it); "" = id
    seed: Optional[int] = None
    shards: int = 1
    estimate_s: float = 0.0
    summary: Optional[Path] = None  # <summaries_dir>/<folder name>: the committed summary of a finished run
    referenced: tuple[str, ...] = ()  # deps named by {run:ID} / {store:ID}: their files must be on this machine

    @property
    def done_file(self) -> Path:
        return self.folder / DONE_FILES[self.script]

    @property
    def local(self) -> bool:
        """Finished here: the run folder holds its result (checkpoints and stores are on this machine)."""
        return self.done_file.is_file()

    @property
    def finished(self) -> bool:
        """Finished here or (summary) elsewhere."""
        return self.local or (self.summary is not None and has_result(self.summary, DONE_FILES[self.script]))

    @property
    def result_folder(self) -> Path:
        """Where its result is read from: the run folder, else the summary."""
        return self.folder if self.local or self.summary is None else self.summary

    def folder_overrides(self) -> list[str]:
        if self.script == "train":
            return [f"train.log_dir={self.folder}", f"hydra.run.dir={self.folder / 'hydra'}"]
        return [f"hydra.run.dir={self.folder}"]


def fraction_tag(f: float) -> str:
    return f"{f:g}"


def curve_runs(cfg: ReportConfig) -> dict[str, RunSpec]:
    """Fig. 7's generated runs: semisup_f<f> (from the pre-training run) and gt_f<f> per fraction,
    and gt_steps_f<f> with equal_steps_control; seeded by report.fig7.seeds (else report.seeds)."""
    curve = cfg.fig7
    if curve is None:
        return {}
    out = {}
    seeds = curve.seeds
    for f in curve.fractions:
        epochs = []
        if curve.scale_epochs:
            epochs.append(f"train.epochs={max(1, round(curve.base_epochs / f))}")
            if curve.base_checkpoint_every:  # about as many checkpoint files as the full-set run writes
                epochs.append(f"train.checkpoint_every={max(1, round(curve.base_checkpoint_every / f))}")
        frac = f"data.gt_fraction={fraction_tag(f)}"
        init = f"train.init_from={{run:{curve.pretrain}}}/checkpoints/last.pt"
        est, ctl = curve.estimate_s, curve.control_estimate_s
        out[f"semisup_f{fraction_tag(f)}"] = RunSpec("train", (*curve.semisup, frac, init, *epochs), seeds=seeds,
                                                     estimate_s=est, tier=curve.tier)  # fmt: skip
        if not (f == 1.0 and curve.gt_full_run):
            out[f"gt_f{fraction_tag(f)}"] = RunSpec("train", (*curve.gt_only, frac, *epochs), seeds=seeds,
                                                    estimate_s=est, tier=curve.tier)  # fmt: skip
        if curve.equal_steps_control:
            extend = f"train.extend_by_steps_of={{run:{curve.pretrain}}}/checkpoints/last.pt"
            out[control_run(f)] = RunSpec("train", (*curve.gt_only, frac, *epochs, extend), seeds=seeds,
                                          estimate_s=ctl, tier=curve.tier)  # fmt: skip
    return out


def control_run(f: float) -> str:
    """Fig. 7's equal-total-steps GT-only run at fraction f (report.fig7.equal_steps_control)."""
    return f"gt_steps_f{fraction_tag(f)}"


def gt_only_run(cfg: ReportConfig, f: float) -> str:
    curve = cfg.fig7
    return curve.gt_full_run if (f == 1.0 and curve.gt_full_run) else f"gt_f{fraction_tag(f)}"


def referenced_runs(cfg: ReportConfig) -> list[tuple[str, str]]:
    """(run id, the script its reader needs: 'train' / 'labels') for every table row, claim and figure point
    (spec ids: a seeded spec stands for its seeds' runs)."""
    need = [(row.run, script) for rows, script in ((cfg.tab1, "labels"), (cfg.tab_s1, "labels"), (cfg.fig5, "labels"),
                                                   (cfg.tab2, "train"), (cfg.tab3, "train"),
                                                   (cfg.tab_boundary, "train")) for row in rows]  # fmt: skip
    for claim in cfg.claims:
        need += [(claim.run, "")] + ([(claim.baseline, "")] if claim.baseline else [])
    if cfg.fig7 is not None:
        need.append((cfg.fig7.pretrain, "train"))
        for f in cfg.fig7.fractions:
            need += [(f"semisup_f{fraction_tag(f)}", "train"), (gt_only_run(cfg, f), "train")]
            if cfg.fig7.equal_steps_control:
                need.append((control_run(f), "train"))
    return need


def _seeds_of(spec: RunSpec, cfg: ReportConfig) -> tuple[int, ...]:
    if spec.script != "train":
        if spec.seeds:
            raise ValueError("report.runs: seeds apply to training runs only (label runs are deterministic)")
        return ()
    return tuple(spec.seeds) if spec.seeds is not None else tuple(cfg.seeds)


def _expand_seeds(specs: dict[str, RunSpec], cfg: ReportConfig) -> tuple[dict[str, tuple[str, RunSpec, Optional[int]]],
                                                                          dict[str, tuple[str, ...]]]:  # fmt: skip
    """Seeded specs -> one spec per seed (id <id>_s<seed>, seed=<seed> appended, references to seeded
    specs pointed at the same seed's run). Returns {run id: (base id, spec, seed)} and {base id: run ids}."""
    seeds = {i: _seeds_of(s, cfg) for i, s in specs.items()}
    out: dict[str, tuple[str, RunSpec, Optional[int]]] = {}
    ids: dict[str, list[str]] = {}
    for base, k in _seed_major(specs, seeds):
        spec = specs[base]
        if k is None:
            out[base] = (base, spec, None)
            ids[base] = [base]
        else:
            def ref(m: re.Match, k: int = k) -> str:
                target = m.group(2)
                if target in seeds and seeds[target]:
                    if k not in seeds[target]:
                        raise ValueError(f"report.runs.{base}: seed {k} refers to {target}, which has no seed {k} "
                                         f"(its seeds: {list(seeds[target])})")
                    return f"{{{m.group(1)}:{target}_s{k}}}"
                return m.group(0)

            rid = f"{base}_s{k}"
            if rid in specs:
                raise ValueError(f"report.runs: {rid!r} clashes with the seed {k} run of {base!r}")
            overrides = tuple(_REF.sub(ref, o) for o in spec.overrides) + (f"seed={k}",)
            after = tuple(_REF.sub(ref, f"{{run:{a}}}")[5:-1] for a in spec.after)
            out[rid] = (base, replace(spec, overrides=overrides, seeds=(), after=after), k)
            ids.setdefault(base, []).append(rid)
    return out, {b: tuple(ids[b]) for b in specs}


def _seed_major(specs: dict[str, RunSpec], seeds: dict[str, tuple[int, ...]]) -> list[tuple[str, Optional[int]]]:
    """(spec id, seed or None) by tier, then plan order; consecutive specs of one tier with the same seeds
    go seed by seed (every row's seed 0, then every row's seed 1, ...), so a report cut short has whole pairs."""
    out: list[tuple[str, Optional[int]]] = []
    ids = sorted(specs, key=lambda i: specs[i].tier)  # stable: plan order within a tier
    i = 0
    while i < len(ids):
        block_seeds, tier = seeds[ids[i]], specs[ids[i]].tier
        j = i
        while j < len(ids) and seeds[ids[j]] == block_seeds and specs[ids[j]].tier == tier:
            j += 1
        block = ids[i:j]
        out += [(b, None) for b in block] if not block_seeds else [(b, k) for k in block_seeds for b in block]
        i = j
    return out


def _order(specs: dict[str, RunSpec]) -> list[str]:
    """Run ids with every run after the runs it refers to: by tier, label runs first within a tier (a run of
    a lower tier, e.g. the GT rows at tier -1, goes before the label runs: it needs none)."""
    deps = {i: sorted({m.group(2) for o in s.overrides for m in _REF.finditer(o)} | set(s.after)) for i, s in specs.items()}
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

    for i in sorted(specs, key=lambda i: (specs[i].tier, specs[i].script != "labels", list(specs).index(i))):
        visit(i, ())
    return out


def plan(cfg: ReportConfig, runs_root: str | Path, repo: str | Path | None = None) -> dict[str, PlannedRun]:
    """Every run of the preset in execution order, with its folder under runs_root/<preset name>
    (summaries under <repo>/<report.summaries_dir>, repo defaulting to this repository)."""
    generated = curve_runs(cfg)
    clash = sorted(set(generated) & set(cfg.runs))
    if clash:
        raise ValueError(f"report.runs: {clash} clash with the ids of Fig. 7's generated runs (report.fig7)")
    unknown = sorted(set(cfg.exclude) - set(cfg.runs))
    if unknown:
        raise ValueError(f"report.exclude: {unknown} are not runs of the preset")
    specs = {**{i: r for i, r in cfg.runs.items() if i not in cfg.exclude}, **generated}
    for run_id, script in referenced_runs(cfg):
        if run_id not in specs:
            raise ValueError(f"report: a table or figure reads run {run_id!r}, which report.runs does not define")
        if script and specs[run_id].script != script:
            raise ValueError(f"report: run {run_id!r} is a {specs[run_id].script} run; its reader needs a {script} run")
    if cfg.label_variant_required and not cfg.label_variant:
        raise ValueError(f"report.label_variant: preset {cfg.name!r} needs the overrides of its label condition "
                         "(e.g. issue #17's realistic segmenter); set them in its conf/report/ file or on the command line")
    expanded, _ = _expand_seeds(specs, cfg)
    base = Path(runs_root) / cfg.name
    labelled: set[str] = set()  # label runs and every run depending on one: they get report.label_variant
    summaries = Path(repo or REPO) / cfg.summaries_dir if cfg.summaries_dir else None
    planned: dict[str, PlannedRun] = {}
    for run_id in _order({i: e[1] for i, e in expanded.items()}):
        spec_base, spec, seed = expanded[run_id]
        common = cfg.train_common if spec.script == "train" else cfg.labels_common
        refs = [m.group(2) for o in spec.overrides for m in _REF.finditer(o)]
        if spec.script == "labels" or any(d in labelled for d in (*refs, *spec.after)):
            labelled.add(run_id)
        variant = cfg.label_variant if run_id in labelled else ()
        overrides = (*cfg.common, *common, *spec.overrides, *variant)
        # the key leaves out where data lives (data_root) so that a moved data root keeps its runs
        keyed = [_REF.sub(lambda m: f"{{{m.group(1)}:{planned[m.group(2)].folder.name}}}", o)
                 for o in overrides if not o.startswith("data_root=")]  # fmt: skip
        digest = config_hash({"script": spec.script, "overrides": keyed}, length=8)
        refs = [m.groups() for o in overrides for m in _REF.finditer(o)]
        for kind, d in refs:
            if kind == "store" and expanded[d][1].script != "labels":
                raise ValueError(f"report.runs.{run_id}: {{store:{d}}} needs a labels run, {d} is a train run")
        deps = tuple(sorted({d for _, d in refs} | set(spec.after)))
        folder = Path(spec.folder) if spec.folder else base / f"{run_id}-{digest}"
        planned[run_id] = PlannedRun(run_id, spec.script, overrides, folder, deps, spec_base, seed, spec.shards,
                                     spec.estimate_s * cfg.estimate_scale,
                                     summaries / folder.name if summaries is not None else None,
                                     tuple(sorted({d for _, d in refs})))  # fmt: skip
    return planned


def first_unfinished_needs_labels(planned: dict[str, PlannedRun]) -> bool:
    """Whether the plan's first unfinished run is a label run or comes after one (trains on its labels);
    False when it is label-free (e.g. the GT rows of tier -1) or every run has finished."""

    def needs(run_id: str) -> bool:
        return planned[run_id].script == "labels" or any(needs(d) for d in planned[run_id].deps)

    return next((needs(i) for i, r in planned.items() if not r.finished), False)


def members(cfg: ReportConfig) -> dict[str, tuple[str, ...]]:
    """Spec id -> the run ids it plans (its seeds' runs, or itself)."""
    return _expand_seeds({**{i: r for i, r in cfg.runs.items() if i not in cfg.exclude}, **curve_runs(cfg)}, cfg)[1]


def resolve_overrides(run: PlannedRun, planned: dict[str, PlannedRun]) -> list[str]:
    """The run's overrides with references replaced: {run:ID} -> folder, {store:ID} -> label store root."""

    def sub(m: re.Match) -> str:
        dep = planned[m.group(2)]
        if m.group(1) == "run":
            return str(dep.folder)
        if not dep.local:
            raise ValueError(f"run {run.id}: {m.group(0)} needs the finished label run {dep.folder} on this machine")
        record = read_json(dep.done_file)
        store = record.get("store") if isinstance(record, dict) else None
        if not isinstance(store, str):
            raise ValueError(f"run {run.id}: {dep.done_file} has no 'store' (the label store path) for {m.group(0)}")
        return store

    return [_REF.sub(sub, o) for o in run.overrides]


@dataclass(frozen=True)
class Outcome:
    id: str
    # finished (found) | ran | failed | blocked | missing (not run: run_missing off) | cut (stopped at the
    # deadline; resumes) | deferred (not started: it would not fit the deadline, or waits for a cut / deferred run)
    status: str
    seconds: float = 0.0
    message: str = ""


NOT_AVAILABLE = ("failed", "blocked", "missing", "cut", "deferred")  # outcomes that leave no result


def command(run: PlannedRun, planned: dict[str, PlannedRun], python: str = sys.executable) -> list[str]:
    """The equivalent script command line (what the report records and prints; its workers call the library)."""
    return [python, SCRIPT_FILES[run.script], *resolve_overrides(run, planned), *run.folder_overrides()]


def worker_overrides(run: PlannedRun, planned: dict[str, PlannedRun]) -> list[str]:
    """The overrides a worker composes: the run's, references resolved, its log dir (no Hydra run dir)."""
    folder = [f"train.log_dir={run.folder}"] if run.script == "train" else []
    return [*resolve_overrides(run, planned), *folder]


@functools.lru_cache(maxsize=1)
def machine_card() -> str:
    """The accelerator runs of this process land on (nvidia-smi's first GPU name), else the CPU: recorded per run."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                             text=True, timeout=20)  # fmt: skip
        names = [n.strip() for n in out.stdout.splitlines() if n.strip()]
        if out.returncode == 0 and names:
            return names[0] + (f" (x{len(names)})" if len(names) > 1 else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def launch(run: PlannedRun, planned: dict[str, PlannedRun], timeout_s: float = 0, python: str = sys.executable) -> Outcome:
    """Run it in worker process(es) (mapping.report.worker; a label run as run.shards shards side by side) in
    the repository root; stdout + stderr to <folder>/run.log; record run.json. Past timeout_s: stopped, "timeout"."""
    from mapping.report import worker  # noqa: PLC0415 (spawns processes)

    cmd = command(run, planned, python)
    run.folder.mkdir(parents=True, exist_ok=True)
    record = {"id": run.id, "script": run.script, "overrides": list(run.overrides), "command": cmd, "card": machine_card()}
    atomic_write_json(run.folder / "run.json", {**record, "status": "running"})
    overrides = worker_overrides(run, planned)
    shards = [[]] if run.shards == 1 else [[f"labels.num_shards={run.shards}", f"labels.shard={k}"]
                                           for k in range(run.shards)]  # fmt: skip
    t0 = time.perf_counter()
    out_dir = run.folder if run.script == "labels" else None
    procs = [worker.start(run.script, [*overrides, *extra], out_dir, run.folder / "run.log", REPO) for extra in shards]
    timed_out = False
    for proc in procs:
        left = None if not timeout_s else max(0.0, timeout_s - (time.perf_counter() - t0))
        proc.join(left)
        if proc.is_alive():
            timed_out = True
            break
    for proc in procs:
        worker.stop(proc)
    codes = [proc.exitcode for proc in procs]
    rc = "timeout" if timed_out else next((c for c in codes if c != 0), 0)
    seconds = time.perf_counter() - t0
    ok = rc == 0 and run.local
    atomic_write_json(run.folder / "run.json", {**record, "returncode": rc, "seconds": seconds,
                                                "status": "finished" if ok else "failed"})  # fmt: skip
    if ok:
        return Outcome(run.id, "ran", seconds)
    if timed_out:
        return Outcome(run.id, "timeout", seconds, f"stopped after {seconds:.0f} s; log: {run.folder / 'run.log'}")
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
    planned: dict[str, PlannedRun], run_missing: bool, timeout_s: int = 0, log=print, parallel: int = 1, launcher=launch,
    deadline_s: float = 0.0, on_finish=None, clock=time.monotonic, unavailable: dict[str, str] | None = None,
) -> dict[str, Outcome]:
    """Launch the unfinished runs (when run_missing); runs after a failed dependency are blocked.

    Up to `parallel` training runs go side by side (one GPU shared by small models: the tiny
    model's step is host-bound, so runs in parallel add throughput). A label run runs alone,
    and a training run starts only after every label run before it in the plan has ended: a
    label run fills the reconstruction / label caches that later runs (and `data.label_store:
    auto`) reuse, and two processes must not build the same cache at once. Runs start in
    plan order as they become free, so `parallel: 1` is the plain sequence.

    With deadline_s (seconds from now): a run starts only if its estimate_s fits in the time left
    (else "deferred"), every launch is stopped at the deadline ("cut"), and runs waiting for a cut
    or deferred run are deferred too. A run referring to a run that finished elsewhere (a summary, no
    run folder here) is blocked: it needs that run's files (checkpoints); so is a run after a finished
    run whose output is not here (`unavailable`: run id -> why, e.g. a label store not restored).
    on_finish(run_id) is called when a run has finished here.
    """
    if parallel < 1:
        raise ValueError(f"report.parallel must be >= 1, got {parallel}")
    t_start = clock()
    left = (lambda: deadline_s - (clock() - t_start)) if deadline_s else (lambda: float("inf"))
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

    def timeout() -> float:
        limit = [t for t in (timeout_s or 0, left() if deadline_s else 0) if t]
        return max(1e-3, min(limit)) if limit else 0

    with ThreadPoolExecutor(max_workers=parallel) as pool:
        while len(out) < len(order):
            for run_id in [r for r in order if r not in out and r not in running.values()]:
                run = planned[run_id]
                if any(d not in out for d in run.deps):
                    continue
                bad = [d for d in run.deps if out[d].status in ("failed", "blocked", "missing")]
                waiting = [d for d in run.deps if out[d].status in ("cut", "deferred")]
                elsewhere = [d for d in run.referenced if not planned[d].local and out[d].status == "finished"]
                missing_output = [f"{d} ({(unavailable or {})[d]})" for d in run.deps if d in (unavailable or {})]
                if run.finished:
                    out[run_id] = Outcome(run_id, "finished")
                    if run.local and on_finish is not None:
                        on_finish(run_id)
                elif bad:
                    out[run_id] = Outcome(run_id, "blocked", message=f"needs {', '.join(bad)}")
                elif waiting:
                    out[run_id] = Outcome(run_id, "deferred", message=f"waits for {', '.join(waiting)}")
                elif missing_output:
                    out[run_id] = Outcome(run_id, "blocked", message=f"needs the output of {', '.join(missing_output)}")
                elif elsewhere:
                    out[run_id] = Outcome(run_id, "blocked", message=f"needs the run folder of {', '.join(elsewhere)} "
                                          "on this machine (finished elsewhere: restore its archive)")  # fmt: skip
                elif not run_missing:
                    out[run_id] = Outcome(run_id, "missing", message=f"no {run.done_file}")
                elif deadline_s and run.estimate_s > left():
                    out[run_id] = Outcome(run_id, "deferred", message=f"estimate {run.estimate_s:.0f} s, "
                                          f"{max(left(), 0):.0f} s left before the deadline")  # fmt: skip
                elif startable(run_id):
                    log(f"[report] running {run_id}: {' '.join(command(run, planned))}")
                    running[pool.submit(launcher, run, planned, timeout())] = run_id
            if not running:
                if len(out) < len(order):  # unreachable for a plan in dependency order
                    raise RuntimeError(f"report: no run can start; left: {[r for r in order if r not in out]}")
                break
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                o = fut.result()
                if o.status == "timeout":
                    cut = deadline_s and left() <= 1.0
                    o = Outcome(o.id, "cut" if cut else "failed", o.seconds,
                                ("at the report's deadline (resumes): " if cut else "timeout: ") + o.message)
                out[running.pop(fut)] = o
                if o.status == "ran" and on_finish is not None:
                    on_finish(o.id)
                log(f"[report] {o.id}: {o.status} in {o.seconds:.0f} s {o.message}".rstrip())
    return {r: out[r] for r in order}
