"""scripts/train.py end to end on the tiny simulated world: simulate, train, evaluate, report; a rerun resumes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _train(data_root: Path, *overrides: str) -> subprocess.CompletedProcess:
    cmd = [
        sys.executable, "scripts/train.py", "+exp=gt", "world=tiny", "world.locations.count=2",
        "world.locations.val_count=1", f"data_root={data_root}", f"hydra.run.dir={data_root}/hydra", "device=cpu",
        "train.batch_size=2", "train.epochs=1", *overrides,
    ]  # fmt: skip
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_train_script_gt_experiment(tmp_path):
    run = _train(tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads((tmp_path / "runs" / "gt" / "report.json").read_text())
    assert report["name"] == "gt" and report["epochs"] == 1 and report["steps"] == 2  # 4 train keyframes
    assert report["val_samples"] == 4 and report["evals"][0]["results"][0]["mode"] == "full"
    assert report["config"]["data"]["targets"] == "gt" and report["config"]["assign"]["mask_aware"] is False
    assert run.stdout.count("| full |") == 1  # the summary's table, once
    assert f"report       {tmp_path}/runs/gt/report.md" in run.stdout and "tensorboard --logdir" in run.stdout
    assert "Warp CUDA warning" not in run.stderr
    _predict_from_the_checkpoint(tmp_path, report)
    # same run name, more epochs: a changed config (the schedule), so resuming must be asked for
    again = _train(tmp_path, "train.epochs=2", "train.resume=force")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resumed from" in again.stderr + again.stdout
    assert json.loads((tmp_path / "runs" / "gt" / "report.json").read_text())["steps"] == 4


def _predict_from_the_checkpoint(data_root: Path, report: dict) -> None:
    """scripts/predict.py on a synthetic GT run: default folder beside the run, no label store, the run's AP."""
    cmd = [sys.executable, "scripts/predict.py", "--checkpoint", str(data_root / "runs/gt/checkpoints/last.pt"),
           "--figures", "1"]  # fmt: skip
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    out = data_root / "runs" / "gt" / "predictions" / "val"
    assert sorted(p.name for p in out.iterdir()) == [  # no masks; the JSON inputs record their data
        "eval.json", "eval.md", "figures", "gt.json", "gt.json.provenance.json", "nuscmap_results.json",
        "predictions.json", "predictions.json.provenance.json",
    ]  # fmt: skip
    assert json.loads((out / "eval.json").read_text())["full"]["mAP"] == report["evals"][-1]["results"][0]["mAP"]
    assert len(list((out / "figures").glob("*.png"))) == 1 and "| full |" in run.stdout
