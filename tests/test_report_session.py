"""report=bench_gpu's GPU sequence on a CPU: jobs with deadlines, a lost machine, archives out and back in.

Slow (~30-60 min on a 2-core machine): run by hand with `pytest -m slow tests/test_report_session.py`.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _job(tmp: Path, machine: str, out: str, archives: str, budget: int, extra: str = "") -> str:
    """One `gpu_session.sh report` job of the smoke preset (`extra`: more report overrides); returns its output."""
    env = {**os.environ, "PRESET": "bench_smoke", "DEVICE": "cpu", "PMT_DATA_ROOT": str(tmp / machine),
           "OUT": str(tmp / out), "ARCHIVES": str(tmp / archives), "BUDGET_S": str(budget), "PACK_S": "60",
           "REPORT_OVERRIDES": f"report.summaries_dir={tmp}/repo/runs report.out_dir={tmp}/repo/report {extra}"}  # fmt: skip
    (tmp / out).mkdir(parents=True, exist_ok=True)
    run = subprocess.run(["bash", "scripts/gpu_session.sh", "report"], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=7200)  # fmt: skip
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    return run.stdout


@pytest.mark.slow
def test_bench_sequence_resumes_across_jobs_and_machines(tmp_path):
    # GT, the labels, then the deadline: singletrip's estimate never fits machine A's (whatever the CPU's
    # speed), so it and the runs after it are left for machine B (the estimate is no part of a run's folder)
    first = _job(tmp_path, "machine_a", "out1", "none", budget=900, extra="report.runs.singletrip.estimate_s=1e6")
    files = sorted(p.name for p in (tmp_path / "out1").iterdir())
    assert "results.tgz" in files and sum(f.startswith("labels-") for f in files) == 2, first[-2000:]
    assert len(files) <= 8
    runs = json.loads((tmp_path / "repo" / "report" / "runs.json").read_text())
    ran = {i for i, r in runs.items() if r["status"].startswith("ran")}
    assert {"gt_s0", "gt_s1", "labels_single", "labels_multi"} <= ran, first[-2000:]  # a seeded GT row first
    assert len(ran) < len(runs)  # the deadline left work for machine B
    # machine A is lost: machine B starts from the archives and the committed summaries alone
    second = _job(tmp_path, "machine_b", "out2", "out1", budget=5400)
    assert "stores / files from" in second and "[unpack] 0 " not in second
    readme = (tmp_path / "repo" / "report" / "README.md").read_text()
    runs = json.loads((tmp_path / "repo" / "report" / "runs.json").read_text())
    finished = [i for i, r in runs.items() if r["status"].startswith(("finished", "ran"))]
    assert len(finished) == len(runs), {i: r["status"] for i, r in runs.items() if i not in finished}
    assert "## Claims" in readme and "**" in readme.split("## Claims")[1]
    # the label runs ran on machine A only: B restored their stores instead of building them again
    labels_b = (tmp_path / "machine_b" / "labels")
    assert labels_b.is_dir() and not (tmp_path / "machine_b" / "recon").exists()
    # any machine rebuilds the report from the summaries (no run folder, no data)
    shutil.rmtree(tmp_path / "machine_b" / "report")
    with tarfile.open(tmp_path / "out2" / "results.tgz") as tar:
        names = [m.name for m in tar.getmembers()]
    assert any(n.startswith("runs/") for n in names) and any(n.startswith(".bench_logs/") for n in names)
    rebuild = subprocess.run(
        ["python", "scripts/report.py", "report=bench_smoke", f"data_root={tmp_path / 'machine_b'}",
         f"report.summaries_dir={tmp_path}/repo/runs", f"report.out_dir={tmp_path}/rebuilt"],
        cwd=ROOT, capture_output=True, text=True, timeout=1800,
    )  # fmt: skip
    assert rebuild.returncode == 0, rebuild.stderr[-3000:]
    assert f"{len(runs)} of {len(runs)} runs finished" in (tmp_path / "rebuilt" / "README.md").read_text()
