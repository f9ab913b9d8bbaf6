"""The reproduction report: run planning, collection from finished run folders, tables, figures, presets."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from mapping.configs import GROUP_SCHEMAS, _schema, register_configs, to_dataclass
from mapping.conventions import EVAL_THRESHOLDS_M, MAP_CLASS_NAMES
from mapping.eval.chamfer_ap import ChamferApResult
from mapping.report.build import build_report, write_report
from mapping.report.config import CurveConfig, ReportConfig, Row, RunSpec
from mapping.report.runs import Outcome, execute, launch, plan, resolve_overrides

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
register_configs()


def _ap(mode: str, per_class: dict[str, float], n: int = 4) -> dict:
    """A Chamfer AP result dict as mapping.eval.chamfer_ap writes it (same AP at every threshold)."""
    ap = np.array([[per_class[c] for c in MAP_CLASS_NAMES]] * len(EVAL_THRESHOLDS_M))
    return ChamferApResult(mode, MAP_CLASS_NAMES, tuple(EVAL_THRESHOLDS_M), ap, (3, 3, 3), (5, 5, 5), n).to_dict()


def _aps(ped: float, div: float, bdry: float) -> dict[str, float]:
    return {"ped_crossing": ped, "divider": div, "boundary": bdry}


def fake_train_run(folder: Path, ped: float, div: float, bdry: float, samples: int = 8) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    report = {"name": folder.name, "train_samples": samples, "val_samples": 4, "epochs": 2, "steps": 7,
              "seconds": 90.0, "evals": [{"epoch": 2, "step": 7, "results": [_ap("full", _aps(ped, div, bdry))]}],
              "config": {}}  # fmt: skip
    (folder / "report.json").write_text(json.dumps(report))


def fake_label_run(folder: Path, full: dict, observed: dict, coverage: dict[str, tuple[str, float]]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    ap = {s: {"full": _ap("full", full), "observed": _ap("observed", observed)} for s in ("train", "val", "all")}
    ap["train"]["full"] = _ap("full", _aps(0.9, 0.9, 0.9))  # train differs: the tables must read val
    d = {"version": 1, "store": f"/stores/{folder.name}", "ap": ap,
         "keyframes": {t: {"split": s, "coverage": c} for t, (s, c) in coverage.items()},
         "timings": {"total_s": 5.0}}  # fmt: skip
    (folder / "label_eval.json").write_text(json.dumps(d))


def small_preset(**kw) -> ReportConfig:
    runs = {
        "lab_s": RunSpec("labels"),
        "lab_m": RunSpec("labels", ("recon.multi_trip=true",)),
        "gt": RunSpec("train", ("+exp=gt",)),
        "pre": RunSpec("train", ("+exp=naive_multi", "data.label_store={store:lab_m}")),
        "lost": RunSpec("train", ("+exp=naive_single",)),
    }
    base = dict(
        name="t", common=("world=tiny",), train_common=("train.epochs=1",), labels_common=("recon=tiny",), runs=runs,
        tab1=(Row("Single-trip", "lab_s"), Row("Multi-trip", "lab_m")),
        tab2=(Row("Ground truth", "gt"), Row("Naive single", "lost"), Row("Multi", "pre")),
        tab_s1=(Row("default", "lab_s"), Row("10", "lab_m", "Resol.")),
        fig5=(Row("Single-trip", "lab_s"), Row("Multi-trip", "lab_m")),
        fig7=CurveConfig(fractions=(0.5, 1.0), pretrain="pre", gt_full_run="gt", base_epochs=4, scale_epochs=True),
    )  # fmt: skip
    return ReportConfig(**{**base, **kw})


# ---------------------------------------------------------------- planning


def test_plan_orders_keys_and_generates_the_curve(tmp_path):
    cfg = small_preset()
    planned = plan(cfg, tmp_path)
    order = list(planned)
    assert order[:2] == ["lab_s", "lab_m"] and order.index("pre") < order.index("semisup_f0.5")
    assert set(planned) == {"lab_s", "lab_m", "gt", "pre", "lost", "semisup_f0.5", "gt_f0.5", "semisup_f1"}
    semi = planned["semisup_f0.5"]
    assert semi.deps == ("pre",) and semi.overrides == (
        "world=tiny", "train.epochs=1", "+exp=semisup", "data.gt_fraction=0.5",
        "train.init_from={run:pre}/checkpoints/last.pt", "train.epochs=8")  # fmt: skip
    assert planned["gt_f0.5"].overrides[-2:] == ("data.gt_fraction=0.5", "train.epochs=8")
    assert planned["lab_s"].overrides == ("world=tiny", "recon=tiny")
    assert all(r.folder.parent == tmp_path / "t" and r.folder.name.startswith(f"{i}-") for i, r in planned.items())
    again = plan(cfg, tmp_path)
    assert {i: r.folder for i, r in again.items()} == {i: r.folder for i, r in planned.items()}  # stable keys
    changed = plan(small_preset(runs={**cfg.runs, "lab_m": RunSpec("labels", ("recon.multi_trip=true", "x=1"))}),
                   tmp_path)  # fmt: skip
    assert changed["lab_m"].folder != planned["lab_m"].folder
    assert changed["pre"].folder != planned["pre"].folder  # its reference changed with it ...
    assert changed["gt"].folder == planned["gt"].folder  # ... the others did not
    given = plan(small_preset(runs={**cfg.runs, "gt": RunSpec("train", ("+exp=gt",), folder="/data/runs/gt")}), tmp_path)
    assert given["gt"].folder == Path("/data/runs/gt") and given["gt"].done_file == Path("/data/runs/gt/report.json")
    moved = plan(small_preset(common=("world=tiny", "data_root=/elsewhere")), tmp_path)
    assert moved["gt"].folder == plan(small_preset(common=("world=tiny", "data_root=/data")), tmp_path)["gt"].folder
    folders = planned["semisup_f1"].folder_overrides()
    folder = planned["semisup_f1"].folder
    assert folders == [f"train.log_dir={folder}", f"hydra.run.dir={folder}/hydra"]


def test_equal_steps_control_curve(tmp_path):
    curve = CurveConfig(fractions=(0.5, 1.0), pretrain="pre", gt_full_run="gt", base_epochs=4, scale_epochs=True,
                        equal_steps_control=True)  # fmt: skip
    cfg = small_preset(fig7=curve)
    planned = plan(cfg, tmp_path / "runs")
    assert {"gt_steps_f0.5", "gt_steps_f1"} <= set(planned)
    ctl = planned["gt_steps_f1"]
    assert ctl.deps == ("pre",) and list(planned).index("pre") < list(planned).index("gt_steps_f1")
    assert ctl.overrides[-3:] == ("data.gt_fraction=1", "train.epochs=4",
                                  "train.extend_by_steps_of={run:pre}/checkpoints/last.pt")  # fmt: skip
    assert "train.init_from" not in " ".join(ctl.overrides)  # GT only: no pre-trained weights
    _finish_fake_runs(planned)
    fake_train_run(planned["gt_steps_f1"].folder, 0.29, 0.25, 0.34, samples=16)
    outcomes = execute(planned, run_missing=False, log=lambda s: None)
    assert outcomes["gt_steps_f0.5"].status == "missing"
    md = write_report(cfg, planned, outcomes, tmp_path / "docs").read_text()
    head = next(ln for ln in md.splitlines() if ln.startswith("| GT fraction |"))
    assert "GT only, equal total steps | gain over it |" in head
    # 100 %: GT-only 25.3, semi-supervised 30.0, equal-steps GT-only 29.3 -> +0.7 over it
    assert _row(md, "| 100 % |")[1:7] == ["16", "25.3", "30.0", "+4.7", "29.3", "+0.7"]
    assert _row(md, "| 50 % |")[5:7] == ["–", "–"]
    assert "gt_steps_f1" in _row(md, "| 100 % |")[7]
    assert len(_row(md, "| 0 % (pre-training only) |")) == len(_row(md, "| 100 % |"))


def test_plan_errors(tmp_path):
    runs = small_preset().runs
    with pytest.raises(ValueError, match="reads run 'nope', which report.runs does not define"):
        plan(small_preset(tab3=(Row("x", "nope"),)), tmp_path)
    with pytest.raises(ValueError, match="run 'lab_s' is a labels run; its reader needs a train run"):
        plan(small_preset(tab2=(Row("x", "lab_s"),)), tmp_path)
    with pytest.raises(ValueError, match=r"report.runs.gt: refers to unknown run\(s\) \['ghost'\]"):
        plan(small_preset(runs={**runs, "gt": RunSpec("train", ("a={run:ghost}",))}), tmp_path)
    cyc = {**runs, "gt": RunSpec("train", ("a={run:lost}",)), "lost": RunSpec("train", ("a={run:gt}",))}
    with pytest.raises(ValueError, match="circular references"):
        plan(small_preset(runs=cyc), tmp_path)
    with pytest.raises(ValueError, match="needs a labels run, gt is a train run"):
        plan(small_preset(runs={**runs, "lost": RunSpec("train", ("a={store:gt}",))}), tmp_path)
    with pytest.raises(ValueError, match=r"\['gt_f0.5'\] clash with the ids of Fig. 7's generated runs"):
        plan(small_preset(runs={**runs, "gt_f0.5": RunSpec("train")}), tmp_path)
    with pytest.raises(ValueError, match=r"report.fig7.fractions must lie in \(0, 1\]"):
        CurveConfig(fractions=(0.0,))
    with pytest.raises(ValueError, match="report.runs.*.script"):
        RunSpec("evaluate")


def test_store_references_resolve_from_the_label_run(tmp_path):
    planned = plan(small_preset(), tmp_path)
    with pytest.raises(ValueError, match=r"\{store:lab_m\} needs the finished label run"):
        resolve_overrides(planned["pre"], planned)
    fake_label_run(planned["lab_m"].folder, _aps(0.1, 0.1, 0.1), _aps(0.2, 0.2, 0.2), {"k": ("val", 0.5)})
    assert resolve_overrides(planned["pre"], planned)[-1] == f"data.label_store=/stores/{planned['lab_m'].folder.name}"
    semi = resolve_overrides(planned["semisup_f0.5"], planned)
    assert f"train.init_from={planned['pre'].folder}/checkpoints/last.pt" in semi


def test_failed_launch_is_recorded(tmp_path):
    """A run goes to a worker process that calls the library; a failing run's record names its error."""
    planned = plan(small_preset(runs={"gt": RunSpec("train", ("+exp=gt", "train.no_such_key=1"))},
                                tab1=(), tab2=(), tab_s1=(), fig5=(), fig7=None), tmp_path)  # fmt: skip
    out = launch(planned["gt"], planned)
    assert out.status == "failed" and out.message.startswith("exit 1 (") and "no_such_key" in out.message, out.message
    record = json.loads((planned["gt"].folder / "run.json").read_text())
    assert record["returncode"] == 1 and record["status"] == "failed" and record["command"][1] == "scripts/train.py"
    log = (planned["gt"].folder / "run.log").read_text()
    assert "[report worker] train" in log and "Traceback" in log


class FakeLauncher:
    """Stands in for launch: records which runs overlap, finishes each run by writing its done
    file. A training run waits (up to 2 s) until `want` runs are in flight, so a scheduler that
    allows them side by side shows it without depending on timing luck."""

    def __init__(self, want: int = 1, fail: tuple[str, ...] = ()):
        self.want, self.fail = want, fail
        self.lock = threading.Condition()
        self.active: set[str] = set()
        self.events: list[tuple[str, str, frozenset]] = []  # (start / end, id, runs in flight then)

    def __call__(self, run, planned, timeout_s):
        with self.lock:
            self.active.add(run.id)
            self.events.append(("start", run.id, frozenset(self.active)))
            self.lock.notify_all()
            if run.script == "train":
                self.lock.wait_for(lambda: len(self.active) >= self.want, timeout=2.0)
        time.sleep(0.01)
        if run.id not in self.fail:
            run.done_file.parent.mkdir(parents=True, exist_ok=True)
            run.done_file.write_text(json.dumps({"store": f"/stores/{run.id}"}))
        with self.lock:
            self.active.discard(run.id)
            self.events.append(("end", run.id, frozenset(self.active)))
        status = "failed" if run.id in self.fail else "ran"
        return Outcome(run.id, status, 0.01)


@pytest.mark.parametrize("parallel", [1, 2, 3])
def test_execute_runs_training_side_by_side_after_the_label_runs(tmp_path, parallel):
    runs = {f"t{i}": RunSpec("train", (f"train.seed={i}",)) for i in range(4)}
    cfg = small_preset(runs={**small_preset().runs, **runs}, parallel=parallel)
    planned = plan(cfg, tmp_path)
    fake = FakeLauncher(want=parallel, fail=("lost",))
    outcomes = execute(planned, run_missing=True, log=lambda s: None, parallel=parallel, launcher=fake)
    assert list(outcomes) == list(planned)
    assert outcomes["lost"].status == "failed" and outcomes["gt"].status == "ran"
    starts = [e for e in fake.events if e[0] == "start"]
    labels = {r for r, p in planned.items() if p.script == "labels"}
    ended: set[str] = set()
    for kind, run_id, active in fake.events:
        if kind == "end":
            ended.add(run_id)
            continue
        assert len(active) <= parallel
        if run_id in labels:
            assert active == {run_id}  # a label run runs alone
        else:
            assert labels <= ended  # training only after every label run
        assert set(planned[run_id].deps) <= ended  # semisup_* after their pre-training run
    assert max(len(a) for _, _, a in starts) == parallel
    if parallel == 1:
        assert [r for _, r, _ in starts] == [r for r in planned if r in {x for _, x, _ in starts}]
    assert len(starts) == len(planned)  # lost failed, but nothing depends on it


def test_execute_blocks_the_dependents_of_a_failed_run(tmp_path):
    planned = plan(small_preset(parallel=2), tmp_path)
    fake = FakeLauncher(want=1, fail=("pre",))
    outcomes = execute(planned, run_missing=True, log=lambda s: None, parallel=2, launcher=fake)
    assert outcomes["pre"].status == "failed"
    assert {outcomes[r].status for r in ("semisup_f0.5", "semisup_f1")} == {"blocked"}
    assert "needs pre" in outcomes["semisup_f1"].message
    assert not any(r.startswith("semisup") for _, r, _ in fake.events)
    with pytest.raises(ValueError, match="report.parallel must be >= 1"):
        small_preset(parallel=0)


# ---------------------------------------------------------------- collection and tables


def _finish_fake_runs(planned) -> None:
    cov_s = {f"s{i}": ("train", c) for i, c in enumerate((0.1, 0.35, 0.4, 0.6))} | {"v0": ("val", 0.9)}
    cov_m = {f"s{i}": ("train", c) for i, c in enumerate((0.5, 0.55, 0.7, 0.8))}
    fake_label_run(planned["lab_s"].folder, _aps(0.095, 0.019, 0.032), _aps(0.236, 0.06, 0.268), cov_s)
    fake_label_run(planned["lab_m"].folder, _aps(0.183, 0.019, 0.107), _aps(0.258, 0.023, 0.262), cov_m)
    fake_train_run(planned["gt"].folder, 0.238, 0.195, 0.327, samples=16)
    fake_train_run(planned["pre"].folder, 0.181, 0.041, 0.174)
    fake_train_run(planned["semisup_f0.5"].folder, 0.25, 0.2, 0.3, samples=8)
    fake_train_run(planned["semisup_f1"].folder, 0.3, 0.25, 0.35, samples=16)


def _row(md: str, start: str) -> list[str]:
    line = next(ln for ln in md.splitlines() if ln.startswith(start))
    return [c.strip() for c in line.strip("|").split("|")]


def test_report_from_finished_run_folders(tmp_path):
    cfg = small_preset()
    planned = plan(cfg, tmp_path / "runs")
    _finish_fake_runs(planned)
    outcomes = execute(planned, run_missing=False, log=lambda s: None)
    assert outcomes["lost"].status == "missing" and "report.json" in outcomes["lost"].message
    assert outcomes["gt_f0.5"].status == "missing" and outcomes["gt"].status == "finished"
    out = tmp_path / "docs"
    md = write_report(cfg, planned, outcomes, out, runs_root=tmp_path / "runs").read_text()
    # Tab. 1: val split, ped. / div. / bdry. / mean in %
    assert _row(md, "| Single-trip | Full BEV range")[2:6] == ["9.5", "1.9", "3.2", "**4.9**"]
    assert _row(md, "| Multi-trip | Observed area only")[2:7] == ["25.8", "2.3", "26.2", "**18.1**", "4"]
    # Tab. 2, a missing run says so in its row
    gt = _row(md, "| Ground truth |")
    assert gt[1:5] == ["23.8", "19.5", "32.7", "**25.3**"] and gt[5] == "16"
    lost = _row(md, "| Naive single |")
    assert lost[1:5] == ["–"] * 4 and re.match(r"lost: missing: no .*/report\.json", lost[-1])
    # Tab. S1 reads the observed area per variant
    assert _row(md, "| ped. |")[1:] == ["23.6", "25.8"] and _row(md, "| AP (observed) |")[1:] == ["default", "Resol. 10"]
    # Fig. 5's numbers: train keyframes only
    assert _row(md, "| Single-trip | 4 |")[2:5] == ["36.2 %", "75.0 %", "25.0 %"]
    # Fig. 7: gt_full_run stands in at 100 %; the missing GT-only run at 50 % leaves the gain open
    assert _row(md, "| 100 % |")[1:5] == ["16", "25.3", "30.0", "+4.7"]
    half = _row(md, "| 50 % |")
    assert half[1:5] == ["8", "–", "25.0", "–"] and "gt_f0.5: missing" in half[5]
    assert _row(md, "| 0 % (pre-training only) |")[3] == "13.2"
    # every link points at a file inside the report's folder: the figures and the runs' committed summaries
    links = re.findall(r"\]\(([^)]+)\)", md)
    summaries = [p for p in links if not p.endswith(".png")]
    assert summaries and all(p.startswith("runs/") and (out / p).is_file() for p in summaries)
    assert json.loads((out / "runs" / "gt.json").read_text())["steps"] == 7  # the run's report.json
    label = json.loads((out / "runs" / "lab_s.json").read_text())
    assert set(label) == {"version", "store", "ap", "keyframes", "timings"} and label["timings"] == {"total_s": 5.0}
    assert (out / "fig5_coverage.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "fig7_semisup.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    runs = json.loads((out / "runs.json").read_text())
    assert runs["lost"]["status"].startswith("missing") and runs["gt"]["command"].startswith("python scripts/train.py")
    assert "world=tiny train.epochs=1 +exp=gt train.log_dir=$REPORT_RUNS_DIR/t/gt-" in runs["gt"]["command"]
    assert "name: t" in (out / "preset.yaml").read_text()


def test_committed_report_names_no_path_of_the_machine(tmp_path):
    """The report's files name no folder of the machine (data root, runs folder, repository) and link to
    nothing outside their folder; commands keep working from the repository root."""
    from mapping.report.runs import REPO

    data = tmp_path / "data"
    runs_root = data / "report"
    cfg = small_preset(common=("world=tiny", f"data_root={data}"))
    planned = plan(cfg, runs_root)
    _finish_fake_runs(planned)
    for run_id in ("gt", "pre"):  # absolute paths in the runs' own records, as real runs write them
        rec = json.loads(planned[run_id].done_file.read_text())
        rec["config"] = {"data_root": str(data), "train": {"log_dir": str(planned[run_id].folder)}}
        planned[run_id].done_file.write_text(json.dumps(rec))
    outcomes = execute(planned, run_missing=False, log=lambda s: None)
    outcomes["lost"] = Outcome("lost", "failed", 1.0, f"exit 1; log: {planned['lost'].folder / 'run.log'}")
    out = tmp_path / "docs"
    write_report(cfg, planned, outcomes, out, runs_root=runs_root)
    texts = {p.relative_to(out).as_posix(): p.read_text()
             for p in out.rglob("*") if p.suffix in (".md", ".json", ".yaml")}  # fmt: skip
    assert "README.md" in texts and "runs/gt.json" in texts and "preset.yaml" in texts
    for name, text in texts.items():
        assert str(tmp_path) not in text and str(REPO) not in text, name
    runs = json.loads(texts["runs.json"])
    assert runs["gt"]["folder"].startswith("$PMT_DATA_ROOT/report/t/gt-")
    cmd = runs["gt"]["command"]
    assert "data_root=$PMT_DATA_ROOT train.epochs=1 +exp=gt train.log_dir=$PMT_DATA_ROOT/report/t/gt-" in cmd
    lost_log = f"$PMT_DATA_ROOT/report/t/{planned['lost'].folder.name}/run.log"
    assert runs["lost"]["status"] == f"failed: exit 1; log: {lost_log}"
    assert json.loads(texts["runs/gt.json"])["config"]["data_root"] == "$PMT_DATA_ROOT"
    assert "data_root=$PMT_DATA_ROOT" in texts["preset.yaml"]
    # a data root inside the repository: plain relative paths, as a user types them there
    from mapping.report.portable import Portable

    inside = Portable.of(REPO, REPO / "data", REPO / "data" / "report")
    text = f"data_root={REPO}/data x={REPO}/data/report/t/a-1/run.log"
    assert inside.text(text) == "data_root=data x=data/report/t/a-1/run.log"
    assert inside.text(f"{REPO}2/x '{REPO}'") == f"{REPO}2/x '.'"  # only whole folder names


def test_failed_dependency_blocks_and_unreadable_run_is_named(tmp_path):
    cfg = small_preset()
    planned = plan(cfg, tmp_path / "runs")
    _finish_fake_runs(planned)
    (planned["semisup_f0.5"].folder / "report.json").unlink()
    (planned["pre"].folder / "report.json").write_text(json.dumps({"evals": []}))  # finished, but no validation
    outcomes = execute(planned, run_missing=False, log=lambda s: None)
    md = write_report(cfg, planned, outcomes, tmp_path / "docs").read_text()
    assert "pre: unreadable: " in md and "no validation result" in md


# ---------------------------------------------------------------- presets and scripts


PRESETS = sorted(p.stem for p in (CONF / "report").glob("*.yaml"))


def test_preset_runs_compose(tmp_path):
    """Every run of every preset composes the configs its script builds (exp names, keys, values).

    Each preset's common overrides are checked once; a run's own overrides once over all presets
    (the presets share experiments), the curve's runs once per shape (they differ in fraction / epochs).
    """
    groups = ("world", "recon", "post", "segmenter", "model", "data", "train", "assign")
    varying = ("data.gt_fraction=", "train.epochs=", "train.checkpoint_every=")
    seen = set()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        for preset in PRESETS:
            report = to_dataclass(compose("config", [f"+report={preset}", "data_root=/data"])["report"],
                                  ReportConfig)  # fmt: skip
            planned = plan(report, tmp_path)
            assert report.name == preset and {r.run for r in report.tab2} <= {r.base or i for i, r in planned.items()}
            for run in planned.values():
                overrides = [re.sub(r"\{(run|store):[^}]+\}", "/ref", o) for o in run.overrides]
                common = (*report.common, *(report.train_common if run.script == "train" else report.labels_common))
                key = (run.script, tuple(o for o in overrides[len(common):] if not o.startswith(varying)))
                if key in seen and (preset, run.script) in seen:
                    continue
                seen |= {key, (preset, run.script)}
                cfg = compose("config", overrides)
                for group in groups if run.script == "train" else groups[:4]:
                    to_dataclass(cfg[group], _schema(GROUP_SCHEMAS[group]))  # raises on a bad value, naming the field


def _report_cfg(data_root: Path) -> ReportConfig:
    """Tab. 2's GT row and Fig. 7's 100 % point on the tiny world: 2 training runs of 1 step."""
    common = ("world=tiny", "world.locations.count=2", "world.locations.val_count=1", "device=cpu", f"data_root={data_root}")
    return ReportConfig(
        name="fast", common=common, runs={"gt": RunSpec("train", ("+exp=gt",))},
        train_common=("train.epochs=1", "train.batch_size=2", "train.max_steps=1", "model.decoder.layers=1"),
        tab2=(Row("Ground truth", "gt"),), fig7=CurveConfig(fractions=(1.0,), pretrain="gt", gt_full_run="gt"),
    )  # fmt: skip


def test_report_runs_the_missing_runs_then_reuses_them(tmp_path):
    cfg = _report_cfg(tmp_path)
    lines: list[str] = []
    path = build_report(cfg, tmp_path / "runs", tmp_path / "out", log=lines.append)
    md = path.read_text()
    assert "2 of 2 runs finished" in md, "\n".join(lines)
    assert sum("running " in ln for ln in lines) == 2
    gt_dir = next((tmp_path / "runs" / "fast").glob("gt-*"))
    semi = json.loads(next((tmp_path / "runs" / "fast").glob("semisup_f1-*/report.json")).read_text())
    assert semi["train_samples"] == 4 and semi["config"]["train"]["init_from"] == f"{gt_dir}/checkpoints/last.pt"
    assert semi["config"]["data"]["gt_fraction"] == 1.0 and semi["config"]["train"]["max_steps"] == 1
    assert re.search(r"\| 100 % \| 4 \| \d+\.\d \| \d+\.\d \| [+-]\d+\.\d \|", md)
    lines.clear()
    build_report(cfg, tmp_path / "runs", tmp_path / "out", log=lines.append)
    assert not any("running " in ln for ln in lines) and "2 of 2 runs available" in lines[-1]


@pytest.mark.slow
def test_cpu_smoke_preset_end_to_end(tmp_path):
    cmd = [sys.executable, "scripts/report.py", "report=cpu_smoke", f"data_root={tmp_path}",
           f"report.out_dir={tmp_path}/out"]
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=3600)
    assert run.returncode == 0, run.stderr[-3000:]
    md = (tmp_path / "out" / "README.md").read_text()
    total = len(json.loads((tmp_path / "out" / "runs.json").read_text()))
    assert f"{total} of {total} runs finished" in md, run.stdout[-3000:]
    for title in ("Tab. 1", "Tab. 2", "Tab. 3", "Tab. S1", "Fig. 5", "Fig. 7"):
        assert f"## {title}" in md
