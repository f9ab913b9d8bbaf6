"""Tables and figure of the realism study (mapping.viz.realism) from label_eval-shaped reports."""

import json

import numpy as np

import mapping.viz.realism as realism


def _ap(m: float) -> dict:
    per = {c: {"mean": m} for c in ("ped_crossing", "divider", "boundary")}
    return {"mAP": m, "AP": per, "num_gt": {c: 3 for c in per}, "num_samples": 2}


def _report(m: float, residual: dict | None = None) -> dict:
    keyframes = {f"t{i}": {"split": "train" if i < 4 else "val", "coverage": 0.1 * (i + 2)} for i in range(6)}
    groups = {"g": {"pose_residual": residual} if residual else {}}
    return {"ap": {s: {"full": _ap(m / 2), "observed": _ap(m), "coverage": {"mean": 0.3}} for s in ("val", "train")},
            "keyframes": keyframes, "timings": {"groups": groups}}


def test_tables_and_figure(tmp_path, capsys):
    clean, hard = tmp_path / "clean.json", tmp_path / "hard.json"
    clean.write_text(json.dumps(_report(0.8)))
    hard.write_text(json.dumps(_report(0.2)))
    pose = tmp_path / "pose.json"
    residual = {"a": {"before": [0.0, 0.0, 0.0]}, "b": {"before": [0.4, -1.0, 0.1], "after": [0.1, 0.2, -0.02]},
                "c": {"before": [0.2, 0.5, -0.1], "after": [0.05, -0.1, 0.0]}}
    pose.write_text(json.dumps(_report(0.5, residual)))
    fig = tmp_path / "cov.png"
    realism.main(["--run", f"clean / single={clean}", "--run", f"hard / single={hard}", "--pose", f"strong / on={pose}",
                  "--figure", str(fig)])
    out = capsys.readouterr().out
    assert "| clean / single | 40.0 | 80.0 | 40.0 | 80.0 | 80.0 / 80.0 / 80.0 |" in out
    # train coverage 0.2, 0.3, 0.4, 0.5: mean 35 %, 3 of 4 >= 30 %, 1 of 4 >= 50 %
    assert "| hard / single | 4 | 35.0 % | 75.0 % | 25.0 % |" in out
    # the first trip is the reference; the mean |misalignment| of the others
    before, after = np.mean([[0.4, 1.0, 0.1], [0.2, 0.5, 0.1]], 0), np.mean([[0.1, 0.2, 0.02], [0.05, 0.1, 0.0]], 0)
    row = " / ".join(f"{x:.3f}" for x in before) + " | " + " / ".join(f"{x:.3f}" for x in after)
    assert f"| strong / on | 25.0 | 50.0 | 50.0 / 50.0 / 50.0 | {row} |" in out
    assert fig.is_file() and fig.stat().st_size > 1000
