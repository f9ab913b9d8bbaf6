"""The batched assignment pass equals the per-problem reference; the vectorised candidate
enumeration equals its definition; the exact subset search agrees with CP-SAT."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch
from scipy import ndimage

from mapping.conventions import BEV, MASK_SPLIT_SHAPE, MapClass
from mapping.geometry import split_by_mask
from mapping.model.model import MapOutputs
from mapping.model.view_transform import DepthBins
from mapping.train.assign import program as lp
from mapping.train.assign import AssignConfig, AssignmentProblem, CostConfig, SolveStatus, assign, assign_batch
from mapping.train.assign.costs import build_problem, build_problems, element_costs, overlap_distance, pad_labels
from mapping.train.assign.matching import HungarianAssigner, MaskAwareAssigner, hungarian_match
from mapping.train.assign.masked_o2o import labels_touching_border
from tests.test_masked_o2o import fold_reference, unfold_reference

L = 20
COST = CostConfig(dice_shape=(16, 8))  # small rasters: warp's CPU backend is serial


def _walks(rng, m: int) -> np.ndarray:
    """(m, L, 2) random smooth normalised polylines, some leaving [0, 1]^2."""
    start = rng.uniform(0.05, 0.95, (m, 1, 2))
    heading = rng.uniform(0, 2 * np.pi, (m, 1))
    turn = np.cumsum(rng.normal(0, 0.15, (m, L)), 1) + heading
    step = rng.uniform(0.01, 0.04, (m, 1))
    return start + np.cumsum(step[..., None] * np.stack([np.cos(turn), np.sin(turn)], -1), 1)


def _rings(rng, m: int) -> np.ndarray:
    """(m, L, 2) closed normalised rings (first == last)."""
    ang = np.linspace(0, 2 * np.pi, L)
    ang[-1] = 0.0
    centre, radius = rng.uniform(0.2, 0.8, (m, 1, 2)), rng.uniform(0.03, 0.1, (m, 1, 1))
    return centre + radius * np.stack([np.cos(ang), np.sin(ang)], -1)[None]


def _labels(rng, g: int) -> tuple[torch.Tensor, torch.Tensor]:
    classes = rng.choice([0, 1, 2], size=g, p=[0.45, 0.2, 0.35])
    pts = np.where((classes == MapClass.PED_CROSSING)[:, None, None], _rings(rng, g), _walks(rng, g))
    return torch.from_numpy(classes).long(), torch.from_numpy(pts).float()


def _masks(rng, b: int) -> torch.Tensor:
    noise = np.stack([ndimage.gaussian_filter(rng.normal(size=MASK_SPLIT_SHAPE), 8) for _ in range(b)])
    return torch.from_numpy(noise > np.quantile(noise, 0.35))


def _case(rng, layers=2, b=3, q=12, sizes=(7, 0, 11)):
    """Random decoder outputs (some predictions ring-like with ped_crossing on top), labels per sample
    (sample 1 without any), masks that cut many predictions."""
    pts = np.concatenate([_walks(rng, layers * b * q - 4 * layers), _rings(rng, 4 * layers)])
    pts = pts[rng.permutation(len(pts))].reshape(layers, b, q, L, 2)
    logits = rng.normal(0, 2, (layers, b, q, 3))
    labels = [_labels(rng, g) for g in sizes]
    return torch.from_numpy(logits).float(), torch.from_numpy(pts).float(), labels, _masks(rng, b)


class _Batch:  # the part of a Batch the assigners read
    def __init__(self, labels, masks):
        self._labels, self.bev_mask, self.size = labels, masks, len(labels)
        self.label_classes, self.label_points = pad_labels(*zip(*labels), L, labels[0][1])

    def labels(self, b):
        return self._labels[b]


def _outputs(logits, points):
    b = logits.shape[1]
    return MapOutputs(
        cls_logits=logits, points=points, bev_seg=torch.zeros(b, 3, 4, 2), pv_seg=torch.zeros(b, 1, 3, 1, 1),
        depth_logits=torch.zeros(b, 1, 2, 1, 1), depth_bins=DepthBins(1.0, 3.0, 1.0),
        bev_grid=BEV.with_resolution(15.0),
        feature_stride=8,
    )  # fmt: skip


def _split_one(points, logits, mask):
    closed = logits.argmax(-1) == MapClass.PED_CROSSING
    return split_by_mask(points, closed, mask, normalized=True, num_points=L)


def _assert_same_problem(a: AssignmentProblem, b: AssignmentProblem):
    # float32 costs of magnitude ~10: the batched pass only changes the shapes of the
    # matrix products (summation order), so the difference is a few float32 ulps
    for name in ("o2o_cost", "sub_cost", "sub_distance"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-5, atol=1e-5, err_msg=name)
    assert np.array_equal(a.sub_owner, b.sub_owner) and np.array_equal(a.label_classes, b.label_classes)


def test_build_problems_equal_the_cost_definitions_per_problem(device, rng):
    dev = torch.device(device)
    logits, points, labels, masks = _case(rng)
    layers, b, q = logits.shape[:3]
    labels = [(c.to(dev), p.to(dev)) for c, p in labels]
    # problems in a mixed order, sample 2 used twice as often as sample 0
    order = [(layer, s) for layer in range(layers) for s in (2, 0, 1, 2)]
    lg = torch.stack([logits[layer, s] for layer, s in order]).to(dev)
    pt = torch.stack([points[layer, s] for layer, s in order]).to(dev)
    sample = [s for _, s in order]
    flat_mask = torch.tensor(sample, device=dev).repeat_interleave(q)
    closed = lg.argmax(-1).flatten() == MapClass.PED_CROSSING
    split = split_by_mask(pt.flatten(0, 1), closed, masks.to(dev), normalized=True, num_points=L, mask_index=flat_mask)
    per_sample = ([c for c, _ in labels], [p for _, p in labels])
    batched = build_problems(lg, pt, sample, *per_sample, split.points, split.source, COST)
    assert sum(int(((c >= 2) & (c <= 4)).sum()) for c in (p.subsegment_counts() for p in batched)) > 5
    for k, (layer, s) in enumerate(order):
        cls, lab = labels[s]
        got = batched[k]
        assert got.num_labels == len(cls) and np.array_equal(got.label_classes, cls.cpu().numpy())
        one = _split_one(pt[k], lg[k], masks[s].to(dev))
        assert np.array_equal(got.subsegment_counts(), one.num_pieces.cpu().numpy())
        if len(cls) == 0:
            continue
        want = element_costs(lg[k], pt[k], cls, lab, COST).double().cpu().numpy()
        np.testing.assert_allclose(got.o2o_cost, want, rtol=1e-5, atol=1e-5)  # float32 sums in another order
        # slot subsegments (predictions with 2..4 pieces): costed like their prediction, distance by definition
        counts = one.num_pieces.cpu().numpy()
        starts = np.cumsum(counts) - counts
        rows = np.concatenate([starts[i] + np.arange(counts[i]) for i in np.flatnonzero((counts >= 2) & (counts <= 4))]
                              + [np.zeros(0, np.int64)])  # fmt: skip
        owner = one.source.cpu().numpy()[rows]
        if len(rows):
            pieces = one.points[torch.from_numpy(rows).to(dev)]
            want_sub = element_costs(lg[k][torch.from_numpy(owner).to(dev)], pieces, cls, lab, COST)
            np.testing.assert_allclose(got.sub_cost[rows], want_sub.double().cpu().numpy(), rtol=1e-5, atol=1e-5)
            want_d = overlap_distance(pieces, lab).double().cpu().numpy()
            np.testing.assert_allclose(got.sub_distance[rows], want_d, rtol=1e-5, atol=1e-5)
        others = np.setdiff1d(np.arange(len(got.sub_owner)), rows)
        assert np.all(got.sub_cost[others] == 0) and np.all(np.isinf(got.sub_distance[others]))
    # one-to-one only: no subsegments at all
    plain = build_problems(lg, pt, sample, *per_sample, None, None, COST)
    for k, (layer, s) in enumerate(order):
        np.testing.assert_allclose(plain[k].o2o_cost, batched[k].o2o_cost, rtol=1e-6, atol=1e-6)
        assert plain[k].sub_owner.size == 0


@pytest.mark.parametrize("solver,single_piece", [("host", False), ("batched", False), ("host", True), ("batched", True)])
def test_mask_aware_assigner_equals_per_sample_reference(rng, solver, single_piece):
    cfg = AssignConfig(cost=COST, num_threads=1, solver=solver, workers=0, single_piece_o2m=single_piece)
    pieces = 0
    for _ in range(2):
        logits, points, labels, masks = _case(rng)
        batch = _Batch(labels, masks)
        matchings = MaskAwareAssigner(cfg)(_outputs(logits, points), batch)
        touches = labels_touching_border(batch.label_points, batch.label_classes, masks).numpy()
        statuses = set()
        for layer in range(logits.shape[0]):
            for s in range(logits.shape[1]):
                split = _split_one(points[layer, s], logits[layer, s], masks[s])
                problem = build_problem(logits[layer, s], points[layer, s], *labels[s], split, cfg.cost)
                if single_piece:  # the paper's |S| = |J| = 1 matches: fold, solve, unfold (assign.masked_o2o)
                    counts = split.num_pieces.numpy()
                    single = (counts == 1) & ~split.uncut.numpy()
                    piece_cost = np.zeros_like(problem.o2o_cost)
                    if single.any() and problem.num_labels:  # each single piece costed as a prediction
                        rows = torch.from_numpy((np.cumsum(counts) - counts)[single])
                        piece_cost[single] = element_costs(logits[layer, s][torch.from_numpy(single)], split.points[rows],
                                                           *labels[s], cfg.cost).double().numpy()  # fmt: skip
                    folded, swapped = fold_reference(problem, piece_cost, single, touches[s][: problem.num_labels])
                    ref = unfold_reference(assign(folded, cfg), swapped)
                    pieces += sum(len(g) == 1 and o < 0 for g, o in zip(ref.o2m, ref.o2o))
                else:
                    ref = assign(problem, cfg)
                got = matchings[layer][s]
                assert got.result.cost == pytest.approx(ref.cost, abs=1e-3)  # see _assert_same_problem
                assert got.result.status == ref.status and len(got.result.unassigned) == len(ref.unassigned)
                assert np.array_equal(got.fully_masked, split.num_pieces.numpy() == 0)
                assert [len(g) for g in got.result.o2m] == [len(g) for g in ref.o2m]
                statuses.add(ref.status)
        assert SolveStatus.EMPTY in statuses and len(statuses) >= 2
    assert (pieces > 0) == single_piece  # the case has single-piece matches, and only with the switch on


def test_hungarian_assigner_equals_per_sample_matching(rng):
    logits, points, labels, masks = _case(rng)
    matchings = HungarianAssigner(COST)(_outputs(logits, points), _Batch(labels, masks))
    for layer in range(logits.shape[0]):
        for s in range(logits.shape[1]):
            ref = hungarian_match(logits[layer, s], points[layer, s], *labels[s], COST)
            got = matchings[layer][s].result
            assert got.cost == pytest.approx(ref.cost, abs=1e-4) and got.status == ref.status
            assert len(got.unassigned) == len(ref.unassigned) and (got.o2o >= 0).sum() == (ref.o2o >= 0).sum()


def test_batched_problems_left_to_worker_processes(rng):
    # one subset per combination only: problems with more surviving subsets go to the host path, here on a
    # worker process; the results equal the host path's
    logits, points, labels, masks = _case(rng)
    outputs, batch = _outputs(logits, points), _Batch(labels, masks)
    wide = dict(candidates_per_subsegment=4, max_label_distance_m=math.inf)
    cfg = AssignConfig(cost=COST, num_threads=1, solver="batched", batched_subsets=1, workers=1, time_limit_s=120.0, **wide)
    assigner = MaskAwareAssigner(cfg)
    got = assigner(outputs, batch)
    assert assigner.left_to_host > 0
    want = MaskAwareAssigner(dataclasses.replace(cfg, solver="host"))(outputs, batch)
    for layer in range(len(got)):
        for a, b in zip(got[layer], want[layer]):
            assert a.result.cost == pytest.approx(b.result.cost, abs=1e-9)
            assert np.array_equal(a.fully_masked, b.fully_masked)


def test_batched_candidates_equal_the_host_candidates(rng):
    from mapping.train.assign.batched import _Hybrid
    from mapping.train.assign.problem import ProblemBatch

    for max_size, per, radius in ((4, 3, 4.0), (3, 4, math.inf), (4, 2, 2.5), (2, 1, 6.0)):
        problems = []
        for _ in range(12):
            q, g = 7, int(rng.integers(0, 10))
            counts = rng.integers(0, 5, size=q)
            s = int(counts.sum())
            problems.append(AssignmentProblem(
                o2o_cost=rng.integers(0, 9, (q, g)) / 1.0, label_classes=rng.integers(0, 3, g).astype(np.int64),
                sub_owner=np.repeat(np.arange(q), counts).astype(np.int64), sub_cost=rng.integers(-5, 20, (s, g)) / 1.0,
                sub_distance=rng.integers(0, 12, (s, g)) / 2.0,
            ))  # fmt: skip
        cfg = AssignConfig(max_subset_size=max_size, candidates_per_subsegment=per, max_label_distance_m=radius)
        h = _Hybrid(ProblemBatch.from_problems(problems, max_size), cfg)
        c = h.cands
        for k, p in enumerate(problems):
            want = lp.candidate_subsets(p, lp.scaled(p.sub_cost, cfg.cost_scale), max_size, per, radius)
            on = c.valid[k].numpy()
            got = sorted((int(i), tuple(int(j) for j in js if j >= 0), int(v))
                         for i, js, v in zip(c.pred[k].numpy()[on], c.labels[k].numpy()[on], c.cost[k].numpy()[on]))
            assert got == sorted(zip(want.pred.tolist(), want.labels, want.cost.tolist()))
            assert not bool(h.overflow[k])


def _candidates_by_definition(p: AssignmentProblem, sub: np.ndarray, max_size, per, radius):
    """Candidate subsets as assign's docstring defines them, one prediction and class at a time."""
    counts = p.subsegment_counts()
    starts = np.cumsum(counts) - counts
    out = []
    for i in np.flatnonzero((counts >= 2) & (counts <= max_size)):
        k, rows = int(counts[i]), starts[i] + np.arange(counts[i])
        for c in np.unique(p.label_classes):
            of_class = np.flatnonzero(p.label_classes == c)
            lists = []
            for r in rows:
                near = [int(j) for j in of_class[np.argsort(p.sub_distance[r, of_class], kind="stable")]]
                near = [j for j in near if p.sub_distance[r, j] <= radius]
                lists.append(near[:per] if per else near)
            for js in sorted({tuple(sorted(t)) for t in itertools.product(*lists) if len(set(t)) == k}):
                costs = [(sum(sub[r, js[perm[s]]] for s, r in enumerate(rows)), perm)
                         for perm in itertools.permutations(range(k))]  # fmt: skip
                cost, perm = min(costs, key=lambda t: t[0])  # first minimum in permutation order
                ordered = tuple(js[perm[s]] for s in range(k))
                if all(p.sub_distance[r, j] <= radius for r, j in zip(rows, ordered)):
                    out.append((int(i), ordered, int(cost)))
    return out


def test_candidate_subsets_equal_their_definition(rng):
    n_found = 0
    for _ in range(40):
        q, g = int(rng.integers(1, 9)), int(rng.integers(1, 10))
        counts = rng.integers(0, 5, size=q)
        s = int(counts.sum())
        p = AssignmentProblem(
            o2o_cost=rng.integers(0, 9, (q, g)) / 1.0,
            label_classes=rng.integers(0, 3, g).astype(np.int64),
            sub_owner=np.repeat(np.arange(q), counts).astype(np.int64),
            sub_cost=rng.integers(-5, 20, (s, g)) / 1.0,  # integer costs: ties in the local matching happen
            sub_distance=rng.integers(0, 12, (s, g)) / 2.0,  # and ties in the distance order
        )
        sub = np.rint(p.sub_cost).astype(np.int64)
        for max_size, per, radius in ((4, 3, 4.0), (3, 0, math.inf), (4, 2, 2.5), (4, 0, 3.0)):
            got = lp.candidate_subsets(p, sub, max_size, per, radius)
            want = _candidates_by_definition(p, sub, max_size, per, radius)
            assert list(zip(got.pred.tolist(), got.labels, got.cost.tolist())) == want
            n_found += len(want)
    assert n_found > 100


def _problem(rng, q, g, counts):
    s = int(sum(counts))
    return AssignmentProblem(
        o2o_cost=rng.integers(-20_000, 100_000, size=(q, g)) / 1e4,
        label_classes=rng.integers(0, 2, size=g).astype(np.int64),
        sub_owner=np.repeat(np.arange(q), counts).astype(np.int64),
        sub_cost=rng.integers(-20_000, 40_000, size=(s, g)) / 1e4,
        sub_distance=np.zeros((s, g)),
    )


def test_enumeration_limit_falls_back_to_cpsat_with_the_same_optimum(rng):
    exhaustive = dict(candidates_per_subsegment=0, max_label_distance_m=math.inf)
    statuses = []
    for _ in range(40):
        p = _problem(rng, 6, 5, rng.integers(0, 4, size=6))
        search = assign(p, AssignConfig(**exhaustive))
        capped = assign(p, AssignConfig(**exhaustive, enumeration_limit=1))
        cpsat = assign(p, AssignConfig(**exhaustive, enumeration_limit=0))
        assert search.cost == pytest.approx(cpsat.cost, abs=1e-9) == capped.cost  # integer grid: exact
        statuses.append((search.status, capped.status))
    assert (SolveStatus.ENUMERATED, SolveStatus.ENUMERATED) in statuses  # one completion was enough
    assert (SolveStatus.ENUMERATED, SolveStatus.OPTIMAL) in statuses  # the search went past one: CP-SAT


def test_batch_defers_only_cpsat_and_keeps_the_order(rng):
    problems = [_problem(rng, 12, 8, rng.integers(0, 4, size=12)) for _ in range(10)]
    cfg = AssignConfig(candidates_per_subsegment=0, max_label_distance_m=math.inf, enumeration_limit=0)
    serial = [assign(p, cfg) for p in problems]
    batched = assign_batch(problems, cfg)
    assert {r.status for r in serial} >= {SolveStatus.OPTIMAL}
    for a, b in zip(serial, batched):
        assert np.array_equal(a.o2o, b.o2o) and a.o2m == b.o2m and a.cost == b.cost and a.status == b.status


def test_build_problems_validation(rng):
    logits, points, labels, _ = _case(rng, layers=1, b=2, sizes=(3, 2))
    lg, pt = logits[0], points[0]  # (2, Q, C), (2, Q, L, 2): two problems
    classes, pts = [c for c, _ in labels], [p for _, p in labels]
    with pytest.raises(ValueError, match="sample"):
        build_problems(lg, pt, [0], classes, pts, None, None, COST)
    with pytest.raises(ValueError, match="sample entries"):
        build_problems(lg, pt, [0, 2], classes, pts, None, None, COST)
    with pytest.raises(ValueError, match="per sample"):
        build_problems(lg, pt, [0, 1], classes, pts[:1], None, None, COST)
    with pytest.raises(ValueError, match="go together"):
        build_problems(lg, pt, [0, 1], classes, pts, pt[0, :2], None, COST)
    with pytest.raises(ValueError, match="non-decreasing"):
        build_problems(lg, pt, [0, 1], classes, pts, pt[0, :2], torch.tensor([5, 1]), COST)
    with pytest.raises(ValueError, match="label_classes must lie"):
        build_problems(lg, pt, [0, 1], [classes[0] + 3, classes[1]], pts, None, None, COST)
    assert build_problems(lg[:0], pt[:0], [], classes, pts, None, None, COST) == []
