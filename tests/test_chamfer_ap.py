"""MapTR Chamfer AP (mapping.eval): hand-computed cases, invariances, observed mode, files, CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mapping.data.records import MapElement, VectorMap
from mapping.eval.chamfer_ap import (
    ScoredElement,
    average_precision,
    chamfer_distance_matrix,
    evaluate_chamfer_ap,
    greedy_match,
    markdown_table,
)
from mapping.eval.io import (
    EvalInputError,
    load_ground_truth,
    load_masks,
    load_predictions,
    save_ground_truth,
    save_masks,
    save_predictions,
)
from mapping.geometry import BevMask, grid_for_mask

REPO = Path(__file__).resolve().parents[1]
GRID = grid_for_mask((256, 128))
DIV, PED, BND = 0, 1, 2


def line(y, x0=0.0, x1=10.0, n=2):
    return np.stack([np.linspace(x0, x1, n), np.full(n, float(y))], axis=1)


def rect(x0, y0, w=4.0, h=2.0):
    return np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + h], [x0, y0 + h], [x0, y0]], dtype=np.float64)


def gt_map(*elements):
    return VectorMap(tuple(MapElement(c, p) for c, p in elements))


def preds(*items):
    return [ScoredElement(c, p, s) for c, p, s in items]


# ----------------------------------------------------------------------------- building blocks


def test_chamfer_distance_by_hand():
    a = np.array([[[0.0, 0.0], [1.0, 0.0]]])
    b = np.array([[[0.0, 1.0], [1.0, 1.0], [3.0, 1.0]]])
    # a -> b: both points 1 away; b -> a: 1, 1, sqrt(5); Chamfer = (1 + (2 + sqrt 5) / 3) / 2
    assert chamfer_distance_matrix(a, b)[0, 0] == pytest.approx(0.5 * (1.0 + (2.0 + np.sqrt(5.0)) / 3.0))


def test_average_precision_envelope_by_hand():
    # TP FP TP FP FP over 4 GT: recall .25 .25 .5 .5 .5, precision 1 .5 2/3 .5 .4
    recall = np.array([0.25, 0.25, 0.5, 0.5, 0.5])
    precision = np.array([1.0, 0.5, 2 / 3, 0.5, 0.4])
    assert average_precision(recall, precision) == pytest.approx(0.25 * 1.0 + 0.25 * 2 / 3)
    assert average_precision(np.zeros(0), np.zeros(0)) == 0.0


def test_greedy_takes_the_single_nearest_gt():
    # MapTR: a prediction whose nearest GT is taken is a false positive, even with another free GT in range
    dist = np.array([[0.0, 0.8], [0.3, 0.5]])
    assert greedy_match(dist, np.array([0.9, 0.8]), 1.0).tolist() == [True, False]
    assert greedy_match(dist, np.array([0.7, 0.8]), 1.0).tolist() == [False, True]  # score order decides


# ----------------------------------------------------------------------------- hand-computed AP


def test_perfect_predictions_give_ap_one():
    gts = {
        "s0": gt_map((DIV, line(0)), (BND, line(5)), (PED, rect(2, -6))),
        "s1": gt_map((DIV, line(-3, n=5)), (PED, rect(-8, 2))),
    }
    ring = rect(-8, 2)
    shifted_start = np.vstack([ring[2:-1], ring[:3]])  # same ring, another start vertex
    pr = {
        "s0": preds((DIV, line(0), 0.9), (BND, line(5), 0.8), (PED, rect(2, -6), 0.7)),
        "s1": preds((DIV, line(-3), 0.6), (PED, shifted_start, 0.5)),
    }
    res = evaluate_chamfer_ap(pr, gts)
    np.testing.assert_allclose(res.ap, 1.0)
    assert res.mean_ap == pytest.approx(1.0)
    assert res.num_gt == (2, 2, 1) and res.num_pred == (2, 2, 1)


@pytest.mark.parametrize(
    "shift, expected",
    [(0.3, [1.0, 1.0, 1.0]), (0.7, [0.0, 1.0, 1.0]), (1.2, [0.0, 0.0, 1.0]), (1.8, [0.0, 0.0, 0.0])],
)
def test_perpendicular_shift_gives_known_per_threshold_ap(shift, expected):
    # a parallel copy shifted by d has Chamfer distance exactly d
    res = evaluate_chamfer_ap({"s": preds((DIV, line(shift), 0.9))}, {"s": gt_map((DIV, line(0)))})
    np.testing.assert_allclose(res.ap[:, DIV], expected)
    assert res.class_ap[DIV] == pytest.approx(np.mean(expected))


def test_duplicates_are_false_positives():
    gts = {"s": gt_map((DIV, line(0)), (DIV, line(8)))}
    # TP (0.9), duplicate of the same GT (0.8) -> FP, TP (0.7): recall .5 .5 1, precision 1 .5 2/3
    pr = {"s": preds((DIV, line(0), 0.9), (DIV, line(0.05), 0.8), (DIV, line(8), 0.7))}
    res = evaluate_chamfer_ap(pr, gts)
    np.testing.assert_allclose(res.ap[:, DIV], 0.5 * 1.0 + 0.5 * 2 / 3)


def test_high_scored_false_positive_halves_ap():
    # FP (0.9, 2 m away) then TP (0.8): recall 0 1, precision 0 .5 -> AP .5 at every threshold
    pr = {"s": preds((DIV, line(2.0), 0.9), (DIV, line(0), 0.8))}
    res = evaluate_chamfer_ap(pr, {"s": gt_map((DIV, line(0)))})
    np.testing.assert_allclose(res.ap[:, DIV], 0.5)


def test_missing_predictions_limit_recall():
    gts = {"a": gt_map((BND, line(0)), (BND, line(8))), "b": gt_map((BND, line(-8)), (BND, line(4)))}
    pr = {"a": preds((BND, line(0), 0.9)), "b": preds((BND, line(-8), 0.4))}
    res = evaluate_chamfer_ap(pr, gts)
    np.testing.assert_allclose(res.ap[:, BND], 0.5)  # precision 1 up to recall 0.5


def test_empty_class_counts_as_zero_in_the_mean():
    gts = {"s": gt_map((DIV, line(0)), (BND, line(5)))}
    res = evaluate_chamfer_ap({"s": preds((DIV, line(0), 0.9), (BND, line(5), 0.8))}, gts)
    assert res.class_ap.tolist() == [1.0, 0.0, 1.0]
    assert res.mean_ap == pytest.approx(2 / 3)  # MapTR averages over every class
    assert res.to_dict()["classes_without_gt"] == ["ped_crossing"]
    # predictions of a class without GT are all false positives: still AP 0
    res = evaluate_chamfer_ap({"s": preds((DIV, line(0), 0.9), (PED, rect(0, 0), 0.9))}, gts)
    assert res.class_ap[PED] == 0.0 and res.num_pred[PED] == 1


def test_no_predictions_at_all():
    gts = {"a": gt_map((DIV, line(0))), "b": gt_map((PED, rect(0, 0)))}
    for pr, missing in (({"a": [], "b": []}, "error"), ({}, "empty")):
        res = evaluate_chamfer_ap(pr, gts, missing=missing)
        assert res.mean_ap == 0.0 and res.num_pred == (0, 0, 0) and res.num_gt == (1, 1, 0)


def test_tied_scores_are_one_operating_point():
    # all scores 1 (pseudo-labels): 1 TP + 1 FP over 2 GT -> (recall .5, precision .5) -> AP .25, in any order
    gts = {"a": gt_map((DIV, line(0))), "b": gt_map((DIV, line(0)))}
    for order in (["a", "b"], ["b", "a"]):
        pr = {"a": preds((DIV, line(0), 1.0)), "b": preds((DIV, line(3), 1.0))}
        res = evaluate_chamfer_ap({k: pr[k] for k in order}, gts)
        np.testing.assert_allclose(res.ap[:, DIV], 0.25)


def test_maptr_buffer_filter():
    # two short collinear segments 1 m apart: Chamfer 1.25 m, but their 2 m flat-capped buffers do not touch
    gts = {"s": gt_map((DIV, np.array([[-0.5, 0.0], [0.0, 0.0]])))}
    pr = {"s": preds((DIV, np.array([[1.0, 0.0], [1.5, 0.0]]), 0.9))}
    assert evaluate_chamfer_ap(pr, gts).ap[:, DIV].tolist() == [0.0, 0.0, 0.0]
    assert evaluate_chamfer_ap(pr, gts, buffer_filter=False).ap[:, DIV].tolist() == [0.0, 0.0, 1.0]


# ----------------------------------------------------------------------------- pairing and invariances


def test_samples_paired_by_token_not_order():
    gts = {"a": gt_map((DIV, line(0))), "b": gt_map((DIV, line(6)))}
    pr = {"b": preds((DIV, line(6), 0.5)), "a": preds((DIV, line(0), 0.9))}
    assert evaluate_chamfer_ap(pr, gts).class_ap[DIV] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="without ground truth"):
        evaluate_chamfer_ap({"zz": []}, gts, missing="empty")
    with pytest.raises(ValueError, match="no predictions for 1"):
        evaluate_chamfer_ap({"a": []}, gts)


def _random_scene(rng, tokens=6):
    gts, pr = {}, {}
    for t in range(tokens):
        els, ps = [], []
        for _ in range(int(rng.integers(0, 6))):
            c = int(rng.integers(0, 3))
            if c == PED:
                pts = rect(*rng.uniform(-20, 20, 2))
            else:
                pts = line(rng.uniform(-14, 14), *np.sort(rng.uniform(-25, 25, 2)))
            els.append((c, pts))
            for _ in range(int(rng.integers(0, 3))):
                # few distinct scores, so ties across and within samples occur
                ps.append((c, pts + rng.normal(0, 0.6, size=2), float(rng.choice([0.3, 0.5, 0.9]))))
        gts[f"tok{t}"] = gt_map(*els)
        pr[f"tok{t}"] = preds(*ps)
    return gts, pr


def test_invariant_to_sample_and_prediction_order(rng):
    for _ in range(5):
        gts, pr = _random_scene(rng)
        ref = evaluate_chamfer_ap(pr, gts)
        keys = list(pr)
        rng.shuffle(keys)
        shuffled = {k: [pr[k][i] for i in rng.permutation(len(pr[k]))] for k in keys}
        gts_shuffled = {k: gts[k] for k in reversed(list(gts))}
        np.testing.assert_array_equal(evaluate_chamfer_ap(shuffled, gts_shuffled).ap, ref.ap)
        assert 0.0 <= ref.mean_ap <= 1.0


def _maptr_reference(pr, gts, threshold, num_classes=3):
    """A transcription of MapTR's eval_map / custom_tpfp_gen / custom_polyline_score (full matrices, STRtree)."""
    import shapely

    from mapping.geometry import resample_polyline

    kw = dict(cap_style="flat", join_style="mitre")
    aps = []
    for c in range(num_classes):
        all_scores, all_tp, num_gts = [], [], 0
        for token in gts:
            # MapTR's get_cls_results: a prediction of exactly 100 points is used as it is
            gen = [(p.points if len(p.points) == 100 else resample_polyline(p.points, 100), p.score)
                   for p in pr[token] if p.cls == c]
            gt = [resample_polyline(e.points, 100) for e in gts[token].elements if e.cls == c]
            num_gts += len(gt)
            tp, fp = np.zeros(len(gen)), np.zeros(len(gen))
            if gen and not gt:
                fp[:] = 1
            elif gen:
                matrix = np.full((len(gen), len(gt)), -100.0)
                pred_buf = [shapely.LineString(g).buffer(2.0, **kw) for g, _ in gen]
                tree = shapely.STRtree(pred_buf)
                for i, gline in enumerate(gt):
                    gbuf = shapely.LineString(gline).buffer(2.0, **kw)
                    for o in tree.query(gbuf):
                        if pred_buf[o].intersects(gbuf):
                            matrix[o, i] = -chamfer_distance_matrix(gen[o][0][None], gline[None])[0, 0]
                covered = np.zeros(len(gt), bool)
                for i in np.argsort([-s for _, s in gen]):
                    if matrix[i].max() >= -threshold and not covered[matrix[i].argmax()]:
                        covered[matrix[i].argmax()] = True
                        tp[i] = 1
                    else:
                        fp[i] = 1
            all_scores += [s for _, s in gen]
            all_tp.append(np.stack([tp, fp], 1))
        tpfp = np.concatenate(all_tp)[np.argsort(-np.array(all_scores))] if all_scores else np.zeros((0, 2))
        ctp, cfp = np.cumsum(tpfp[:, 0]), np.cumsum(tpfp[:, 1])
        eps = np.finfo(np.float32).eps
        aps.append(average_precision(ctp / max(num_gts, eps), ctp / np.maximum(ctp + cfp, eps)))
    return np.array(aps)


def test_matches_a_transcription_of_maptr(rng):
    # distinct scores and offsets around the thresholds; MapTR's own code path as the oracle
    for _ in range(4):
        gts, pr = _random_scene(rng, tokens=5)
        jitter = lambda p: ScoredElement(p.cls, p.points + rng.normal(0, 0.5, 2), rng.uniform())  # noqa: E731
        pr = {t: [jitter(p) for p in ps] for t, ps in pr.items()}
        res = evaluate_chamfer_ap(pr, gts)
        for i, thr in enumerate(res.thresholds):
            np.testing.assert_allclose(res.ap[i], _maptr_reference(pr, gts, thr), atol=1e-12)


def _uneven(points, rng, n=100):
    """n points along a polyline at random arc-length positions (ends kept): same line, uneven spacing."""
    from mapping.geometry import resample_polyline

    dense = resample_polyline(points, 2000)
    idx = np.sort(rng.choice(np.arange(1, 1999), n - 2, replace=False))
    return dense[np.concatenate([[0], idx, [1999]])]


def test_prediction_of_exactly_the_resample_count_is_kept_as_maptr_does(rng):
    # GT y = 0 over x in [0, 20]; prediction y = 0.3 on the same span, 100 points of which 98 lie in x < 2:
    # as it is (MapTR) its far GT points find no prediction point nearby (Chamfer ~ 4 m), resampled it is 0.3 m
    gts = {"s": gt_map((DIV, line(0, 0, 20)))}
    pts = np.concatenate([line(0.3, 0, 2, 99), [[20.0, 0.3]]])
    pr = {"s": preds((DIV, pts, 0.9))}
    kept, resampled = evaluate_chamfer_ap(pr, gts), evaluate_chamfer_ap(pr, gts, keep_exact_count=False)
    assert kept.ap[:, DIV].tolist() == [0.0, 0.0, 0.0] and resampled.ap[:, DIV].tolist() == [1.0, 1.0, 1.0]
    assert kept.to_dict()["protocol"]["keep_exact_count"] and not resampled.keep_exact_count
    # one point more or less: resampled either way
    for n in (99, 101):
        other = {"s": preds((DIV, np.concatenate([line(0.3, 0, 2, n - 1), [[20.0, 0.3]]]), 0.9))}
        assert evaluate_chamfer_ap(other, gts).ap[:, DIV].tolist() == [1.0, 1.0, 1.0]
    # against the MapTR transcription with 100-point predictions of uneven spacing among the others
    for _ in range(3):
        gts, pr = _random_scene(rng, tokens=5)
        pr = {t: [ScoredElement(p.cls, _uneven(p.points, rng) if k % 2 else p.points + rng.normal(0, 0.4, 2),
                                rng.uniform()) for k, p in enumerate(ps)] for t, ps in pr.items()}  # fmt: skip
        res = evaluate_chamfer_ap(pr, gts)
        for i, thr in enumerate(res.thresholds):
            np.testing.assert_allclose(res.ap[i], _maptr_reference(pr, gts, thr), atol=1e-12)


def _ap_in_order(order, tp, num_gt):
    """MapTR's AP for predictions ranked in the given order (its cumulative curve, no tie handling)."""
    hit = tp[list(order)].astype(np.float64)
    ctp, cfp = np.cumsum(hit), np.cumsum(1.0 - hit)
    eps = np.finfo(np.float32).eps
    return average_precision(ctp / max(num_gt, eps), ctp / np.maximum(ctp + cfp, eps))


def test_tied_scores_give_the_lowest_ap_of_any_order(rng):
    import itertools

    from mapping.eval.chamfer_ap import class_average_precision

    spread = []
    for _ in range(25):
        scores = rng.choice([0.9, 0.6, 0.6, 0.6, 0.3], size=7)
        tp = rng.random(7) < 0.5
        num_gt = int(tp.sum()) + int(rng.integers(0, 3))
        groups = [np.flatnonzero(scores == v) for v in sorted(set(scores), reverse=True)]
        aps = [_ap_in_order(np.concatenate(perm), tp, num_gt)
               for perm in itertools.product(*(itertools.permutations(g) for g in groups))]  # fmt: skip
        grouped = class_average_precision(scores, tp, num_gt)
        assert grouped == pytest.approx(min(aps), abs=1e-12)  # the pessimistic order: false positives first
        fp_first = np.concatenate([g[np.argsort(tp[g], kind="stable")] for g in groups])
        assert _ap_in_order(fp_first, tp, num_gt) == pytest.approx(grouped, abs=1e-12)
        spread.append(max(aps) - min(aps))
    assert max(spread) > 0.05  # the order matters in these draws, so the bound is a real choice


# ----------------------------------------------------------------------------- observed area


def _band_mask():
    mask = np.ones(GRID.shape, bool)
    mask[:, 60:68] = False  # y in [-0.94, 0.94) m unobserved
    return BevMask(mask, GRID)


def test_observed_mode_splits_gt_by_the_mask():
    masks = {"s": _band_mask()}
    long_line = np.array([[5.0, -10.0], [5.0, 10.0]])
    gts = {"s": gt_map((BND, long_line), (DIV, np.array([[0.0, -0.5], [3.0, 0.5]])))}  # the divider is masked
    from mapping.eval.observed import mask_elements

    pieces = mask_elements(gts["s"].elements, masks["s"])
    assert [int(e.cls) for e in pieces] == [BND, BND]
    pr = {"s": preds((BND, pieces[0].points, 0.9), (BND, pieces[1].points, 0.8))}
    observed = evaluate_chamfer_ap(pr, gts, masks=masks)
    assert observed.num_gt == (0, 0, 2) and observed.mode == "observed"
    np.testing.assert_allclose(observed.ap[:, BND], 1.0)
    full = evaluate_chamfer_ap(pr, gts)
    assert full.num_gt == (1, 0, 1) and full.class_ap[BND] < 1.0
    # a prediction across the band matches both GT pieces only when predictions are masked too
    pr_long = {"s": preds((BND, long_line, 0.9))}
    assert evaluate_chamfer_ap(pr_long, gts, masks=masks).class_ap[BND] < 1.0
    np.testing.assert_allclose(evaluate_chamfer_ap(pr_long, gts, masks=masks, mask_predictions=True).ap[:, BND], 1.0)
    with pytest.raises(ValueError, match="mask for every token"):
        evaluate_chamfer_ap(pr, {**gts, "t": gt_map()}, masks=masks, missing="empty")


def test_observed_mode_cut_polygons():
    from mapping.eval.observed import mask_elements

    crossing = rect(-2.0, -3.0, w=4.0, h=6.0)  # spans the band
    closed = mask_elements((MapElement(PED, crossing),), _band_mask())
    assert len(closed) == 2 and all(np.array_equal(e.points[0], e.points[-1]) for e in closed)
    opened = mask_elements((MapElement(PED, crossing),), _band_mask(), reclose_cut_polygons=False)
    assert len(opened) == 2 and not any(np.array_equal(e.points[0], e.points[-1]) for e in opened)


# ----------------------------------------------------------------------------- output, files, CLI


def test_result_dict_and_markdown():
    res = evaluate_chamfer_ap({"s": preds((DIV, line(0.7), 0.9))}, {"s": gt_map((DIV, line(0)))})
    d = json.loads(json.dumps(res.to_dict()))
    assert d["AP"]["divider"] == {"0.5": 0.0, "1.0": 1.0, "1.5": 1.0, "mean": pytest.approx(2 / 3)}
    assert d["mAP"] == pytest.approx(2 / 9) and d["num_gt"]["divider"] == 1
    table = markdown_table(res, per_threshold=True).splitlines()
    assert table[0] == "| mode | divider | ped_crossing | boundary | mAP | mAP@0.5m | mAP@1.0m | mAP@1.5m |"
    assert table[2] == "| full | 66.7 | 0.0 | 0.0 | 22.2 | 0.0 | 33.3 | 33.3 |"


def test_files_round_trip(tmp_path, rng):
    gts, pr = _random_scene(rng, tokens=3)
    save_predictions(tmp_path / "p.json", pr)
    save_ground_truth(tmp_path / "g.json", gts)
    save_masks(tmp_path / "m.npz", {t: _band_mask() for t in gts})
    pr2, gts2 = load_predictions(tmp_path / "p.json"), load_ground_truth(tmp_path / "g.json")
    masks = load_masks(tmp_path / "m.npz")
    np.testing.assert_array_equal(evaluate_chamfer_ap(pr2, gts2).ap, evaluate_chamfer_ap(pr, gts).ap)
    assert set(masks) == set(gts) and masks["tok0"].grid == GRID


@pytest.mark.parametrize(
    "content, message",
    [
        ("[1, 2]", "top level must be an object"),
        ("{not json", "not valid JSON"),
        ('{"t": {"cls": 0}}', "sample 't' must map to a list"),
        ('{"t": [{"cls": 0, "points": [[0, 0], [1, 1]]}]}', "element 0: missing field 'score'"),
        ('{"t": [{"cls": 7, "points": [[0, 0], [1, 1]], "score": 1}]}', "field 'cls' must be an int"),
        ('{"t": [{"cls": 0, "points": [[0, 0]], "score": 1}]}', "field 'points' must hold >= 2"),
        ('{"t": [{"cls": 0, "points": [[0, 0], [1, "a"]], "score": 1}]}', "field 'points' must be a list"),
        ('{"t": [{"cls": 0, "points": [[0, 0], [1, 1]], "score": "high"}]}', "field 'score' must be a finite"),
    ],
)
def test_malformed_predictions_name_the_problem(tmp_path, content, message):
    path = tmp_path / "preds.json"
    path.write_text(content)
    with pytest.raises(EvalInputError, match=message) as info:
        load_predictions(path)
    assert str(path) in str(info.value)


def test_malformed_masks(tmp_path):
    np.savez(tmp_path / "m.npz", t=np.ones((256, 128), dtype=np.uint8))
    with pytest.raises(EvalInputError, match="mask 't' must be a 2-D bool array"):
        load_masks(tmp_path / "m.npz")
    with pytest.raises(EvalInputError, match="file not found"):
        load_masks(tmp_path / "none.npz")


def _run_cli(*args):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, str(REPO / "scripts" / "evaluate.py"), *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)


def test_evaluate_script(tmp_path):
    gts = {"a": gt_map((DIV, line(0)), (BND, np.array([[5.0, -10.0], [5.0, 10.0]])))}
    save_ground_truth(tmp_path / "g.json", gts)
    save_predictions(tmp_path / "p.json", {"a": preds((DIV, line(0.7), 0.9))})
    save_masks(tmp_path / "m.npz", {"a": _band_mask()})
    out = tmp_path / "res" / "eval"
    files = ("--pred", tmp_path / "p.json", "--gt", tmp_path / "g.json", "--masks", tmp_path / "m.npz")
    proc = _run_cli(*files, "--out", out)
    assert proc.returncode == 0, proc.stderr
    results = json.loads((tmp_path / "res" / "eval.json").read_text())
    assert set(results) == {"full", "observed"}
    assert results["full"]["AP"]["divider"]["1.0"] == 1.0 and results["observed"]["num_gt"]["boundary"] == 2
    assert (tmp_path / "res" / "eval.md").read_text() == proc.stdout
    (tmp_path / "bad.json").write_text('{"a": [{"cls": 0, "points": [[0, 0], [1, 1]]}]}')
    proc = _run_cli("--pred", tmp_path / "bad.json", "--gt", tmp_path / "g.json", "--out", out)
    assert proc.returncode == 2 and "bad.json" in proc.stderr and "'score'" in proc.stderr


def test_evaluate_script_resample_switch(tmp_path):
    save_ground_truth(tmp_path / "g.json", {"s": gt_map((DIV, line(0, 0, 20)))})
    pts = np.concatenate([line(0.3, 0, 2, 99), [[20.0, 0.3]]])  # 100 unevenly spaced points
    save_predictions(tmp_path / "p.json", {"s": preds((DIV, pts, 0.9))})
    import importlib.util

    spec = importlib.util.spec_from_file_location("_evaluate_script", REPO / "scripts" / "evaluate.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)  # in process: the CLI itself is tested by test_evaluate_script
    files = ["--pred", str(tmp_path / "p.json"), "--gt", str(tmp_path / "g.json")]
    for flag, ap in (([], 0.0), (["--resample-all"], 1.0)):
        assert script.main([*files, *flag, "--out", str(tmp_path / "eval")]) == 0
        result = json.loads((tmp_path / "eval.json").read_text())["full"]
        assert result["AP"]["divider"]["mean"] == ap and result["protocol"]["keep_exact_count"] is not bool(flag)
