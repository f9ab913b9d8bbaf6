"""Report runs over seeds, spread over machines: seeded plans, mean ± std tables, claims, summaries, deadlines."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from mapping.conventions import EVAL_THRESHOLDS_M, MAP_CLASS_NAMES
from mapping.data.io import DataError
from mapping.eval.chamfer_ap import ChamferApResult
from mapping.eval.lengths import length_stats
from mapping.eval.chamfer_ap import ScoredElement
from mapping.data.records import MapElement, VectorMap
from mapping.report.build import write_report
from mapping.report.collect import read_train_result
from mapping.report.config import Claim, CurveConfig, ReportConfig, Row, RunSpec
from mapping.report.runs import Outcome, execute, first_unfinished_needs_labels, plan
from mapping.report.stats import mean_std, paired, t_quantile
from mapping.report.summaries import read_result, write_summary
from mapping.train.run_report import RunReport
from tests.test_report import _row, fake_label_run

CLASSES = ("ped_crossing", "divider", "boundary")


def _result(mode: str, ped: float, div: float, bdry: float) -> dict:
    per = {"ped_crossing": ped, "divider": div, "boundary": bdry}
    ap = np.array([[per[c] for c in MAP_CLASS_NAMES]] * len(EVAL_THRESHOLDS_M))
    return ChamferApResult(mode, MAP_CLASS_NAMES, tuple(EVAL_THRESHOLDS_M), ap, (3, 3, 3), (5, 5, 5), 4).to_dict()


def fake_seeded_run(folder, seed: int, ped: float, div: float, bdry: float, bdry_len: float = 10.0) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    lengths = {"score_threshold": 0.3, "num_samples": 4, "classes": {
        c: {"predicted_m": bdry_len if c == "boundary" else 5.0, "predicted_count": 2.0, "gt_m": 40.0, "gt_count": 3.0,
            "gt_observed_m": 20.0, "label_m": 18.0, "label_count": 2.5} for c in MAP_CLASS_NAMES}}  # fmt: skip
    report = {"name": folder.name, "device": "cuda:0", "world_size": 1, "epochs": 2, "steps": 7, "train_samples": 8,
              "val_samples": 4, "seconds": 60.0, "step_seconds_median": 0.05, "data_seconds_median": 0.01,
              "losses": {"loss": 1.0}, "history": [{"epoch": 1, "step": 4, "losses": {"loss": 2.0}}],
              "evals": [{"epoch": 2, "step": 7, "results": [_result("full", ped, div, bdry),
                                                            _result("observed", ped + 0.1, div, bdry)],
                         "markdown": "| mode |", "lengths": lengths}],
              "config": {"seed": seed, "data_root": "/tmp/d", "train": {"log_dir": "/tmp/d/report/x"}}}  # fmt: skip
    (folder / "report.json").write_text(json.dumps(report))


def seeded_preset(**kw) -> ReportConfig:
    runs = {
        "lab": RunSpec("labels"),
        "gt": RunSpec("train", ("+exp=gt",)),
        "naive": RunSpec("train", ("+exp=naive_multi",)),
        "pmt": RunSpec("train", ("+exp=multitrip",)),
        "abl": RunSpec("train", ("+exp=ablation/r2_tau30",), tier=1),
        "once": RunSpec("train", ("+exp=gt", "train.lr=1"), seeds=()),
    }
    base = dict(
        name="s", common=("world=tiny", "data_root=/tmp/d"), runs=runs, seeds=(0, 1, 2),
        tab1=(Row("Single", "lab"),), tab2=(Row("GT", "gt"), Row("naive", "naive"), Row("PMT", "pmt")),
        tab_boundary=(Row("naive", "naive"), Row("PMT", "pmt")),
        claims=(Claim("PMT beats naive", "pmt", baseline="naive", paper="13.2 vs 10.5"),
                Claim("GT reaches 60 %", "gt", threshold=0.6, paper="(issue 20)"),
                Claim("boundaries", "pmt", baseline="naive", cls="boundary")),
        fig7=CurveConfig(fractions=(0.5, 1.0), pretrain="pmt", gt_full_run="gt", seeds=(0, 1), tier=2),
        summaries_dir="summaries", resume_hint="bash scripts/gpu_session.sh report_train",
    )  # fmt: skip
    return ReportConfig(**{**base, **kw})


def test_seeded_plan_ids_overrides_order_and_references(tmp_path):
    planned = plan(seeded_preset(), tmp_path / "runs", repo=tmp_path)
    order = list(planned)
    assert order[0] == "lab" and planned["lab"].seed is None and "seed=" not in " ".join(planned["lab"].overrides)
    # tier 0, seed by seed: every row's seed 0 before any seed 1; the unseeded run keeps its id
    tier0 = [i for i in order if planned[i].base in ("gt", "naive", "pmt", "once")]
    assert tier0 == ["gt_s0", "naive_s0", "pmt_s0", "gt_s1", "naive_s1", "pmt_s1", "gt_s2", "naive_s2", "pmt_s2",
                     "once"]  # fmt: skip
    assert order.index("abl_s2") < order.index("semisup_f0.5_s0")  # tier 1 before Fig. 7's tier 2
    assert planned["gt_s1"].overrides[-1] == "seed=1" and planned["gt_s1"].base == "gt" and planned["gt_s1"].seed == 1
    semi = planned["semisup_f0.5_s1"]
    assert semi.deps == ("pmt_s1",) and "train.init_from={run:pmt_s1}/checkpoints/last.pt" in semi.overrides
    assert "semisup_f0.5_s2" not in planned and "gt_f0.5_s0" in planned and "gt_f1_s0" not in planned
    assert len({r.folder for r in planned.values()}) == len(planned)  # seeds land in their own folders
    assert planned["gt_s0"].summary == tmp_path / "summaries" / planned["gt_s0"].folder.name
    with pytest.raises(ValueError, match="seed 2 refers to pmt, which has no seed 2"):
        plan(seeded_preset(runs={**seeded_preset().runs, "pmt": RunSpec("train", seeds=(0, 1)),
                                 "x": RunSpec("train", ("a={run:pmt}",))}, fig7=None), tmp_path)  # fmt: skip
    with pytest.raises(ValueError, match="seeds apply to training runs only"):
        plan(seeded_preset(runs={**seeded_preset().runs, "lab": RunSpec("labels", seeds=(0,))}), tmp_path)


def _finish(planned, values) -> None:
    for run_id, run in planned.items():
        if run.base in values and run.seed in values[run.base]:
            fake_seeded_run(run.folder, run.seed, *values[run.base][run.seed])


VALUES = {  # (ped, div, bdry) per seed
    "gt": {0: (0.70, 0.60, 0.65), 1: (0.66, 0.62, 0.67), 2: (0.68, 0.61, 0.66)},
    "naive": {0: (0.10, 0.05, 0.10), 1: (0.12, 0.07, 0.09), 2: (0.11, 0.06, 0.08)},
    "pmt": {0: (0.24, 0.18, 0.01), 1: (0.25, 0.19, 0.00), 2: (0.26, 0.17, 0.02)},
}


def test_seeded_tables_claims_and_missing_runs(tmp_path):
    cfg = seeded_preset()
    planned = plan(cfg, tmp_path / "runs", repo=tmp_path)
    _finish(planned, VALUES)
    fake_label_run(planned["lab"].folder, {c: 0.1 for c in CLASSES}, {c: 0.3 for c in CLASSES}, {"k": ("val", 0.5)})
    outcomes = execute(planned, run_missing=False, log=lambda s: None)
    md = write_report(cfg, planned, outcomes, tmp_path / "docs").read_text()
    gt = _row(md, "| GT |")
    means = [np.mean([VALUES["gt"][s][k] for s in range(3)]) for k in range(3)]
    stds = [np.std([VALUES["gt"][s][k] for s in range(3)], ddof=1) for k in range(3)]
    assert gt[1] == f"{100 * means[0]:.1f} ± {100 * stds[0]:.1f}" and gt[5] == "3 of 3"
    # claims: PMT - naive over seeds; the boundary claim fails on every seed; GT clears 60 %
    pmt_minus = [np.mean(VALUES["pmt"][s]) - np.mean(VALUES["naive"][s]) for s in range(3)]
    claim = _row(md, "| PMT beats naive |")
    assert claim[1] == "13.2 vs 10.5" and claim[2] == f"{100 * np.mean(pmt_minus):+.1f} ± {100 * np.std(pmt_minus, ddof=1):.1f} (n = 3)"
    assert claim[5] == "**holds**" and claim[3].startswith("s0: ")
    assert _row(md, "| boundaries |")[5] == "**fails**" and _row(md, "| GT reaches 60 % |")[5] == "**holds**"
    # the boundary study reads the length diagnostics
    row = _row(md, "| PMT | 14.7")  # mAP of PMT's seeds: (24+18+1, 25+19+0, 26+17+2) / 3
    assert row[4] == "10.0" and row[6] == "40.0" and row[7] == "20.0" and row[8] == "18.0" and row[9] == "0.25 ± 0.00"
    # what is missing: Fig. 7's runs and the unseeded run, each with its command and the resume hint
    section = md.split("## What is missing")[1].split("## Runs")[0]
    assert "To resume: bash scripts/gpu_session.sh report_train" in section
    assert "| once | missing" in section and "python scripts/train.py" in section and "semisup_f0.5_s0" in section


def test_summaries_stand_in_for_run_folders(tmp_path):
    cfg = seeded_preset(fig7=None, summaries_dir="docs/summaries")  # inside the report: rows link to them
    planned = plan(cfg, tmp_path / "runs", repo=tmp_path)
    _finish(planned, VALUES)
    summary = write_summary(planned["gt_s0"].folder, "train", planned["gt_s0"].summary, "/tmp/d", tmp_path)
    assert not (summary / "report.json").exists() and (summary / "report.json.gz").is_file()  # gzipped: it travels
    saved = read_result(summary, "report.json")
    assert saved["config"]["data_root"] == "<data_root>" and saved["config"]["train"]["log_dir"] == "<data_root>/report/x"
    again = write_summary(planned["gt_s0"].folder, "train", tmp_path / "again", "/tmp/d", tmp_path)
    assert (again / "report.json.gz").read_bytes() == (summary / "report.json.gz").read_bytes()  # reproducible bytes
    back = read_train_result(summary)
    assert back.seed == 0 and back.full.mean == pytest.approx(np.mean(VALUES["gt"][0]), abs=1e-5)
    # the run folder is gone (another machine): the summary makes it finished, and its dependants are told why
    import shutil

    shutil.rmtree(planned["gt_s0"].folder)
    again = plan(seeded_preset(fig7=None, summaries_dir="docs/summaries",
                               runs={**cfg.runs, "dep": RunSpec("train", ("a={run:gt}",))}),
                 tmp_path / "runs", repo=tmp_path)  # fmt: skip
    assert again["gt_s0"].finished and not again["gt_s0"].local and again["gt_s0"].result_folder == summary
    outcomes = execute(again, run_missing=True, log=lambda s: None, launcher=lambda *a: Outcome(a[0].id, "ran"))
    assert outcomes["gt_s0"].status == "finished"
    assert outcomes["dep_s0"].status == "blocked" and "needs the run folder of gt_s0" in outcomes["dep_s0"].message
    md = write_report(cfg, again, outcomes, tmp_path / "docs").read_text()
    assert "finished (summary)" in md and f"](summaries/{summary.name})" in md  # the committed summary, no copy
    assert not (tmp_path / "docs" / "runs" / "gt_s0.json").exists() and (tmp_path / "docs" / "runs" / "gt_s1.json").is_file()
    outside = plan(seeded_preset(fig7=None, runs={**cfg.runs, "dep": RunSpec("train", ("a={run:gt}",))}),
                   tmp_path / "runs", repo=tmp_path)  # fmt: skip
    elsewhere = write_report(seeded_preset(fig7=None), outside, outcomes, tmp_path / "report2").read_text()
    assert "](../" not in elsewhere  # summaries outside the report folder: never linked


class SlowLauncher:
    """Stands in for launch: a run takes `seconds` unless its timeout is shorter (then it reports "timeout")."""

    def __init__(self, seconds: float):
        self.seconds, self.started = seconds, []

    def __call__(self, run, planned, timeout_s):
        self.started.append(run.id)
        if timeout_s and timeout_s < self.seconds:
            time.sleep(timeout_s)
            return Outcome(run.id, "timeout", timeout_s)
        time.sleep(self.seconds)
        fake_seeded_run(run.folder, run.seed or 0, 0.1, 0.1, 0.1)
        return Outcome(run.id, "ran", self.seconds)


def test_deadline_defers_what_does_not_fit_and_cuts_what_runs_over(tmp_path):
    runs = {"a": RunSpec("train", ("x=1",), estimate_s=0.1), "b": RunSpec("train", ("x=2",), estimate_s=0.1),
            "big": RunSpec("train", ("x=3",), estimate_s=100.0), "after": RunSpec("train", ("y={run:big}",))}
    cfg = ReportConfig(name="d", runs=runs, tab2=(Row("a", "a"),))
    planned = plan(cfg, tmp_path)
    fast = SlowLauncher(0.05)
    outcomes = execute(planned, True, log=lambda s: None, launcher=fast, deadline_s=5.0)
    assert outcomes["a"].status == outcomes["b"].status == "ran"
    assert outcomes["big"].status == "deferred" and "estimate 100 s" in outcomes["big"].message
    assert outcomes["after"].status == "deferred" and "waits for big" in outcomes["after"].message
    assert "big" not in fast.started
    slow = SlowLauncher(5.0)  # estimates too low: the deadline stops the run, which resumes later
    cut = execute(plan(ReportConfig(name="e", runs={"a": RunSpec("train", estimate_s=0.1)}), tmp_path), True,
                  log=lambda s: None, launcher=slow, deadline_s=0.3)  # fmt: skip
    assert cut["a"].status == "cut" and "deadline" in cut["a"].message
    with pytest.raises(ValueError, match="report.deadline_s must be >= 0"):
        ReportConfig(deadline_s=-1)


def test_stats_and_verdict_rule():
    assert mean_std([1.0, 2.0, 3.0]) == (2.0, 1.0, 3) and mean_std([]) [2] == 0
    assert t_quantile(3) == pytest.approx(2.919986, abs=1e-5) and t_quantile(1) == float("inf")
    assert paired({0: 0.3, 1: 0.31, 2: 0.29}, {0: 0.2, 1: 0.2, 2: 0.21}).verdict() == "holds"
    assert paired({0: 0.1, 1: 0.12, 2: 0.1}, {0: 0.2, 1: 0.2, 2: 0.21}).verdict() == "fails"
    assert paired({0: 0.3, 1: 0.1, 2: 0.25}, {0: 0.2, 1: 0.2, 2: 0.2}).verdict() == "inconclusive"
    assert paired({0: 0.3}, {0: 0.2}).verdict() == "holds (n = 1)" and paired({0: 0.3}, {1: 0.2}).verdict() == "missing"
    d = paired({0: 0.7, 1: 0.65}, 0.6)
    assert d.seeds == (0, 1) and d.differences == pytest.approx((0.1, 0.05))


def test_run_report_records_round_trip_and_name_bad_fields(tmp_path):
    fake_seeded_run(tmp_path / "r", 3, 0.2, 0.3, 0.4)
    d = json.loads((tmp_path / "r" / "report.json").read_text())
    rep = RunReport.from_json(d)
    assert rep.evals[-1].result("observed").mean_ap == pytest.approx((0.3 + 0.3 + 0.4) / 3)
    assert rep.evals[-1].lengths.of("boundary").label_m == 18.0 and rep.history[0].losses == {"loss": 2.0}
    assert RunReport.from_json(json.loads(json.dumps(rep.to_json()))).to_json() == rep.to_json() == d
    bad = {**d, "steps": "many"}
    with pytest.raises(DataError, match="x.json: missing or malformed field"):
        RunReport.from_json(bad, "x.json")
    broken = {**d, "evals": [{"epoch": 1, "step": 1, "results": [{"mode": "full"}]}]}
    with pytest.raises(DataError, match=r"evals\[0\]"):
        RunReport.from_json(broken, "x.json")


def test_length_stats_measure_predicted_against_gt_and_labels():
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    gt = {"a": VectorMap((MapElement(2, line), MapElement(0, line + [0, 3]))), "b": VectorMap(())}
    preds = {"a": (ScoredElement(2, line[:, :] * [0.5, 1], 0.9), ScoredElement(2, line, 0.1))}
    labels = {"a": VectorMap((MapElement(2, line * [0.8, 1]),))}
    s = length_stats(preds, gt, labels=labels)
    b = s.of("boundary")
    assert s.num_samples == 2 and b.predicted_m == pytest.approx(2.5) and b.predicted_count == 0.5
    assert b.gt_m == pytest.approx(5.0) and b.label_m == pytest.approx(4.0) and b.gt_observed_m is None
    assert b.predicted_per_gt == pytest.approx(0.5) and s.of("divider").predicted_m == 0.0
    assert type(s).from_json(json.loads(json.dumps(s.to_json()))) == s


def _preset(name: str, *extra: str) -> ReportConfig:
    from hydra import compose, initialize_config_dir  # noqa: PLC0415

    from mapping.configs import register_configs, to_dataclass  # noqa: PLC0415
    from tests.test_report import CONF  # noqa: PLC0415

    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return to_dataclass(compose("config", [f"+report={name}", "data_root=/data", *extra])["report"], ReportConfig)


def test_bench_presets_plan_the_issue_20_report(tmp_path):
    bench = _preset("bench_gpu")
    planned = plan(bench, tmp_path, repo=tmp_path)
    order = list(planned)
    assert order[:3] == ["gt_s0", "gt_s1", "gt_s2"]  # the GT row's seeds first: they need no labels
    assert order[3:5] == ["labels_single", "labels_multi"] and planned["labels_single"].shards == 4
    assert order[5:9] == ["naive_single_s0", "singletrip_s0", "naive_multi_s0", "multitrip_s0"]  # then Tab. 2
    tab2 = {"gt", "naive_single", "singletrip", "naive_multi", "multitrip"}
    last_tab2 = max(order.index(i) for i, r in planned.items() if r.base in tab2)
    assert all(order.index(i) > last_tab2 for i, r in planned.items() if r.base.startswith(("ablation", "bdry", "semisup")))
    for row in (*bench.tab2, *bench.tab3, *bench.tab_boundary):
        assert len([r for r in planned.values() if r.base == row.run]) == 3  # every row: 3 seeds
    assert {r.seed for r in planned.values() if r.base.startswith("semisup")} == {0, 1}  # Fig. 7: 2 seeds
    assert planned["naive_single_s0"].deps == ("labels_single",) and planned["gt_s0"].deps == ()
    assert "train.init_from={run:multitrip_s1}/checkpoints/last.pt" in planned["semisup_f0.05_s1"].overrides
    assert "train.epochs=600" in planned["gt_f0.05_s0"].overrides  # equal steps at 5 %
    # Fig. 7's runs build the model of the pre-training run (its checkpoint must fit) and of the GT row
    from mapping.run_config import compose_run  # noqa: PLC0415

    def model(run_id: str):
        return compose_run([o for o in planned[run_id].overrides if "{" not in o and "data_root" not in o]).model

    pre = model("multitrip_s0")
    assert model("semisup_f0.05_s0") == pre and model("gt_steps_f1_s0") == pre and model("gt_s0") == pre
    with pytest.raises(ValueError, match="report.label_variant: preset 'bench_gpu_realistic' needs"):
        plan(_preset("bench_gpu_realistic", "report.label_variant=[]"), tmp_path)
    real = plan(_preset("bench_gpu_realistic"), tmp_path, repo=tmp_path)
    assert "bdry_no_dice_s0" not in real and "semisup_f0.1_s0" not in real
    # GT runs never see labels: the same folder names (so the same committed summaries) as bench_gpu's
    assert real["gt_s1"].folder.name == planned["gt_s1"].folder.name and real["gt_s1"].summary == planned["gt_s1"].summary
    for i in ("labels_multi", "naive_multi_s0", "singletrip_s2"):
        assert real[i].overrides[-1] == "segmenter=synthetic_realistic" and real[i].folder.name != planned[i].folder.name


def test_a_lower_tier_runs_before_the_label_runs_side_by_side(tmp_path):
    runs = {**seeded_preset().runs, "gt": RunSpec("train", ("+exp=gt",), tier=-1),
            "naive": RunSpec("train", ("+exp=naive_multi",), after=("lab",))}
    planned = plan(seeded_preset(runs=runs, fig7=None), tmp_path / "runs", repo=tmp_path)
    order = list(planned)
    assert order[:4] == ["gt_s0", "gt_s1", "gt_s2", "lab"] and order[4:7] == ["naive_s0", "pmt_s0", "naive_s1"]
    events: list[tuple[str, str]] = []

    def launcher(run, planned, timeout_s):
        events.append(("start", run.id))
        time.sleep(0.05)
        events.append(("end", run.id))
        return Outcome(run.id, "ran", 0.05)

    assert not first_unfinished_needs_labels(planned)  # a fresh machine's first job: no segmentations yet
    for k in range(3):
        fake_seeded_run(planned[f"gt_s{k}"].folder, k, 0.5, 0.5, 0.5)
    assert first_unfinished_needs_labels(planned)  # next: the label run
    fake_label_run(planned["lab"].folder, {c: 0.1 for c in CLASSES}, {c: 0.2 for c in CLASSES}, {"k": ("val", 0.5)})
    assert first_unfinished_needs_labels(planned)  # next: naive_s0, trained on the label run's labels
    for i in [i for i in planned if not planned[i].finished]:
        fake_seeded_run(planned[i].folder, planned[i].seed or 0, 0.5, 0.5, 0.5)
    assert not first_unfinished_needs_labels(planned)  # all finished
    planned = plan(seeded_preset(runs=runs, fig7=None), tmp_path / "again", repo=tmp_path)
    out = execute(planned, True, log=lambda s: None, parallel=3, launcher=launcher)
    assert all(o.status == "ran" for o in out.values())
    assert {r for _, r in events[:3]} == {"gt_s0", "gt_s1", "gt_s2"}  # the three seeds side by side
    assert events.index(("start", "lab")) > max(events.index(("end", f"gt_s{k}")) for k in range(3))
    assert events[events.index(("start", "lab")) + 1] == ("end", "lab")  # then the label run, alone


def test_runs_after_a_label_run_from_elsewhere_wait_for_its_store(tmp_path):
    from mapping.report.build import missing_stores  # noqa: PLC0415

    data = tmp_path / "data"
    runs = {"lab": RunSpec("labels"), "pseudo": RunSpec("train", ("+exp=naive_multi",), after=("lab",))}
    cfg = ReportConfig(name="w", runs=runs, common=(f"data_root={data}",), tab2=(Row("p", "pseudo"),),
                       summaries_dir="summaries")  # fmt: skip
    planned = plan(cfg, data / "report", repo=tmp_path)
    store = data / "labels" / "world" / "multi_trip-x"
    fake_label_run(planned["lab"].folder, {c: 0.1 for c in CLASSES}, {c: 0.2 for c in CLASSES}, {"k": ("val", 0.5)})
    label_eval = json.loads((planned["lab"].folder / "label_eval.json").read_text())
    (planned["lab"].folder / "label_eval.json").write_text(json.dumps({**label_eval, "store": str(store)}))
    write_summary(planned["lab"].folder, "labels", planned["lab"].summary, str(data), tmp_path)
    import shutil  # noqa: PLC0415

    shutil.rmtree(planned["lab"].folder)  # another machine: the label run is a summary, its store not unpacked
    assert read_result(planned["lab"].summary, "label_eval.json")["store"] == "<data_root>/labels/world/multi_trip-x"
    gone = missing_stores(planned, str(data))
    assert list(gone) == ["lab"] and "unpack its archive" in gone["lab"]
    out = execute(planned, True, log=lambda s: None, launcher=lambda *a: Outcome(a[0].id, "ran"), unavailable=gone)
    assert out["lab"].status == "finished" and out["pseudo"].status == "blocked"
    assert "needs the output of lab" in out["pseudo"].message
    store.mkdir(parents=True)
    (store / "index.json").write_text("{}")  # the archive is back: the dependants may run
    assert missing_stores(planned, str(data)) == {}
