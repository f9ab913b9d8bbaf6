"""Oracle pseudo-labels (mapping.labels.oracle) on conf/world/tiny.yaml: the post-processing
of the true BEV scored against the GT, and the entry script scripts/eval_oracle_post.py.

The tiny world (one 60 x 60 m four-way junction, 2 trips x 2 keyframes) has dashed
dividers of 2-3 m dashes whose last dash the world's edge (unobserved land) cuts, zebra
crossings and curbs. The AP bounds leave one missed or spurious element per class of
margin (8 GT dividers, 8 crossings, 15 boundaries: one miss costs 1/8 = 0.125); the
post-processing before the oracle existed scored divider AP 0.25 here (every dash
dropped before joining, and the cut last dash removed as mask-touching), so the bounds
fail without the fixes.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mapping.configs import register_configs, to_dataclass
from mapping.conventions import PSEUDO_LABEL_PAD_PX, MapClass, RoadClass, pseudo_label_grid
from mapping.data.synthetic import WorldConfig, build_location, plan_trips
from mapping.labels.oracle import (
    OracleRunConfig,
    evaluate_oracle,
    markdown_report,
    oracle_class_map,
    oracle_label,
    world_keyframes,
)
from mapping.labels.post import PostConfig

ROOT = Path(__file__).resolve().parents[1]
MIN_AP = {"divider": 0.85, "ped_crossing": 0.85, "boundary": 0.9}


@pytest.fixture(scope="module")
def tiny() -> WorldConfig:
    from hydra import compose, initialize_config_dir

    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return to_dataclass(compose("config", overrides=["world=tiny"]).world, WorldConfig)


@pytest.fixture(scope="module")
def evaluation(tiny):
    return evaluate_oracle(tiny, PostConfig())


def test_tiny_world_upper_bound(evaluation):
    for result in (evaluation.full, evaluation.observed):
        ap = dict(zip(result.class_names, result.class_ap))
        for name, bound in MIN_AP.items():
            assert ap[name] >= bound, f"{result.mode} AP of {name}: {ap[name]:.3f} < {bound}"
        # one element per painted line / crossing / curb: dashes joined, stripes closed
        assert result.num_pred == result.num_gt
    assert len(evaluation.tokens) == 4 and len(evaluation.post_seconds) == 4
    assert np.all(evaluation.post_seconds > 0) and np.all(evaluation.post_cpu_seconds >= 0)
    assert np.all((evaluation.coverage > 0.3) & (evaluation.coverage < 1.0))  # off-world land is unobserved
    summary = evaluation.to_dict()
    assert summary["full"]["AP"]["divider"]["mean"] == pytest.approx(evaluation.full.class_ap[0])
    assert summary["post_ms_per_keyframe"]["wall_median_ms"] > 0
    assert "| full |" in markdown_report(evaluation, "tiny") and "| observed |" in markdown_report(evaluation, "tiny")


def test_keyframes_are_the_simulators(tiny):
    location = build_location(tiny, 0)
    plans = plan_trips(tiny, location)
    want = [(p.frame_token(int(i)), p.ego_to_world_true[i]) for p in plans for i in np.flatnonzero(p.is_keyframe)]
    got = [(k.token, k.ego_to_world) for _, k in world_keyframes(tiny)]
    assert [t for t, _ in got] == [t for t, _ in want] and all(np.array_equal(a, b) for (_, a), (_, b) in zip(got, want))
    assert [k.token for _, k in world_keyframes(tiny, every=3)] == [want[0][0], want[3][0]]
    assert list(world_keyframes(tiny, split="val")) == []  # tiny has no val location
    with pytest.raises(ValueError, match="no keyframes"):
        evaluate_oracle(tiny, split="val")
    with pytest.raises(ValueError, match="split"):
        next(world_keyframes(tiny, split="test"))
    with pytest.raises(ValueError, match="every"):
        OracleRunConfig(every=0)


def test_oracle_label_is_postprocessed_true_bev(tiny):
    location = build_location(tiny, 0)
    pose = plan_trips(tiny, location)[0].ego_to_world_true[0]
    class_map = oracle_class_map(location, pose)
    grid = pseudo_label_grid()
    assert class_map.shape == grid.padded(PSEUDO_LABEL_PAD_PX).shape and class_map.dtype == np.uint8
    # true classes only: paint of arrows / text / stop lines is road in the taxonomy
    assert set(np.unique(class_map)) <= {int(c) for c in RoadClass} - {int(RoadClass.BACKGROUND)}
    label = oracle_label(location, pose)
    assert label.mask.shape == grid.shape and label.coverage == pytest.approx(label.mask.mean())
    inner = class_map[PSEUDO_LABEL_PAD_PX:-PSEUDO_LABEL_PAD_PX, PSEUDO_LABEL_PAD_PX:-PSEUDO_LABEL_PAD_PX]
    truth = inner != RoadClass.MASK
    assert (label.mask & truth).sum() / (label.mask | truth).sum() > 0.99
    assert {e.cls for e in label.vectors.elements} == {int(c) for c in MapClass}


def test_entry_script_writes_json_and_markdown(tmp_path):
    out = tmp_path / "ref"
    cmd = [
        sys.executable, "scripts/eval_oracle_post.py", "world=tiny", "post=reference", f"+oracle.out={out}",
        f"hydra.run.dir={tmp_path / 'run'}",
    ]  # fmt: skip
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["world"] == "tiny" and record["post"] == "reference" and record["num_keyframes"] == 4
    assert record["post_config"]["join_gap_px"] == 0.0 and record["post_config"]["lane_min_skeleton_px"] == 50.0
    assert set(record["post_ms_per_keyframe"]) == {"wall_median_ms", "wall_p90_ms", "cpu_median_ms", "cpu_p90_ms"}
    # the reference loses the short dashes (and keeps zebra stripes apart): why the defaults depart
    assert record["full"]["AP"]["divider"]["mean"] < 0.5 and record["full"]["AP"]["ped_crossing"]["mean"] < 0.5
    assert "| full |" in out.with_suffix(".md").read_text()
