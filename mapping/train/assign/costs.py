"""Matching costs between predicted map elements and (pseudo-)labels (MapTR + MapVR).

Inputs are torch tensors on the model's device:
- logits (Q, C): class logits (sigmoid / focal convention, C = 3 map classes);
- points (Q, L, 2): normalised (u, v) in [0, 1]^2 (mapping.conventions.normalize_points);
- label classes (G,) and label points (G, L, 2), same coordinates; polygon labels (class
  in POLYGON_CLASSES) are closed, first point == last point;
- subsegments: the unmasked pieces of each prediction, resampled to L points, in the
  same coordinates: a mapping.geometry.MaskSplit (split_by_mask(..., normalized=True))
  or, per prediction, a (k, L, 2) tensor / array or a list of (L, 2) pieces.

c_o2o(q, g) = w_cls focal(q, cls g) + w_pts min_perm sum_l |q_l - g_perm(l)|_1
              + w_dice Dice(raster q, raster g),
with the permutations of g (mapping.geometry.permutations_torch: polyline both
directions, polygon every start point of the closed ring in both directions), rasters
at DICE_COST_SHAPE (rows along -x, MapVR's 64 x 128) with polylines as exp(-d^2/2) and
polygons as sigmoid(+-d^2/4), the prediction rendered the way its label's class is.
A subsegment is costed like its prediction (same logits) against every label; the
prediction's raster mode follows the label as well. Costs are evaluated in float32
(float64 inputs stay float64), whatever autocast gives.

`build_problems` evaluates the AssignmentProblems of many (sample, decoder layer) pairs in
one batched pass on the predictions' device: each sample's predictions of every layer and
their subsegments against its labels (a few launches per sample), every soft raster of
the batch in one launch, and one copy of all matrices to the host; `build_problem` is the
one-problem case.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mapping.conventions import BEV, POLYGON_CLASSES, BevGrid
from mapping.geometry import MaskSplit, permutations_torch
from mapping.train.assign.config import CostConfig
from mapping.train.assign.problem import AssignmentProblem
from mapping.train.losses_raster import render_elements


def focal_class_cost(logits: torch.Tensor, label_classes: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """(Q, G) MapTR FocalLossCost: positive minus negative focal term of each label's class."""
    p = logits.sigmoid()
    eps = 1e-12
    neg = -(1 - p + eps).log() * (1 - alpha) * p.pow(gamma)
    pos = -(p + eps).log() * alpha * (1 - p).pow(gamma)
    return (pos - neg)[:, label_classes]


def point_l1_cost(points: torch.Tensor, label_points: torch.Tensor, is_polygon: torch.Tensor) -> torch.Tensor:
    """(Q, G) min over the label's permutations (mapping.geometry) of the L1 distance summed over points and coords."""
    return _point_l1(points, *permutations_torch(label_points, is_polygon))


def _point_l1(points: torch.Tensor, perms: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """point_l1_cost from the labels' permutations (G, K, L, 2) and their valid mask (G, K)."""
    g, k, n, _ = perms.shape
    d = torch.cdist(points.flatten(1)[None], perms.reshape(1, g * k, 2 * n), p=1)[0].view(points.shape[0], g, k)
    return d.masked_fill(~valid[None], float("inf")).min(-1).values


def dice_cost(pred: torch.Tensor, target: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    """(A, B) 1 - Dice between flattened rasters pred (A, N) and target (B, N) (MapVR batch_dice_cost)."""
    num = 2 * pred @ target.T
    den = (pred * pred).sum(-1)[:, None] + (target * target).sum(-1)[None, :]
    return 1 - num / (den + eps)


def overlap_distance(a: torch.Tensor, b: torch.Tensor, grid: BevGrid = BEV) -> torch.Tensor:
    """(A, B) metres: the smaller of the two directed mean nearest-vertex distances.

    Small when one element lies along the other, e.g. a label fragment along a
    prediction's subsegment, whichever is shorter.
    """
    scale = torch.tensor(
        [grid.x_range[1] - grid.x_range[0], grid.y_range[1] - grid.y_range[0]], dtype=a.dtype, device=a.device
    )
    na, la, _ = a.shape
    nb, lb, _ = b.shape
    d = torch.cdist((a * scale).reshape(1, na * la, 2), (b * scale).reshape(1, nb * lb, 2))[0].view(na, la, nb, lb)
    a_to_b = d.min(3).values.mean(1)
    b_to_a = d.min(1).values.mean(2)
    return torch.minimum(a_to_b, b_to_a)


def stack_subsegments(
    subsegments: MaskSplit | Sequence, num_points: int, like: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Subsegments (a MaskSplit, or per prediction (k_i, L, 2) / a list of (L, 2)) -> (S, L, 2), owner (S,)."""
    if isinstance(subsegments, MaskSplit):
        if subsegments.points.ndim != 3 or tuple(subsegments.points.shape[1:]) != (num_points, 2):
            raise ValueError(f"subsegments.points must be (S, {num_points}, 2), got {tuple(subsegments.points.shape)}")
        return subsegments.points.to(device=like.device, dtype=like.dtype), subsegments.source.to(like.device).long()
    pieces, owner = [], []
    for i, subs in enumerate(subsegments):
        if subs is None or len(subs) == 0:
            continue
        if isinstance(subs, torch.Tensor):
            t = subs
        elif isinstance(subs, np.ndarray):
            t = torch.from_numpy(subs)
        else:
            t = torch.stack([torch.as_tensor(piece) for piece in subs])
        if t.ndim != 3 or tuple(t.shape[1:]) != (num_points, 2):
            raise ValueError(f"subsegments[{i}] must be (k, {num_points}, 2), got {tuple(t.shape)}")
        pieces.append(t.to(device=like.device, dtype=like.dtype))
        owner += [i] * t.shape[0]
    if not pieces:
        return like.new_zeros((0, num_points, 2)), torch.zeros(0, dtype=torch.long, device=like.device)
    return torch.cat(pieces), torch.tensor(owner, dtype=torch.long, device=like.device)


def _raster_modes(label_is_polygon: np.ndarray) -> list[bool]:
    """The raster modes (False: polyline, True: polygon) some label needs, in that order."""
    return [m for m in (False, True) if bool((label_is_polygon == m).any())]


def _render(points: torch.Tensor, modes: list[bool], label_points: torch.Tensor, label_is_polygon: torch.Tensor, cfg):
    """One soft-raster launch: E elements once per mode, then the labels -> ({mode: (E, N)}, (G, N))."""
    e = points.shape[0]
    elem_modes = torch.cat([torch.full((e,), m, dtype=torch.bool) for m in modes]).to(points.device)
    rasters = render_elements(
        torch.cat([points] * len(modes) + [label_points]),
        torch.cat([elem_modes, label_is_polygon]),
        cfg.dice_shape,
        cfg.tau_line,
        cfg.tau_polygon,
    ).flatten(1)
    return {m: rasters[k * e : (k + 1) * e] for k, m in enumerate(modes)}, rasters[len(modes) * e :]


def _dice(elem: dict[bool, torch.Tensor], labels: torch.Tensor, label_is_polygon: torch.Tensor, modes: list[bool]):
    """(E, G) Dice cost with each element's raster in the mode of the label it is compared to."""
    by_mode = {m: dice_cost(elem[m], labels) for m in modes}
    if len(modes) == 1:
        return by_mode[modes[0]]
    return torch.where(label_is_polygon[None, :], by_mode[True], by_mode[False])


@torch.no_grad()
def element_costs(
    logits: torch.Tensor,
    points: torch.Tensor,
    label_classes: torch.Tensor,
    label_points: torch.Tensor,
    cfg: CostConfig,
) -> torch.Tensor:
    """(E, G) c_o2o of E elements (logits (E, C), points (E, L, 2)) against G labels."""
    is_polygon = torch.isin(label_classes, torch.tensor(sorted(POLYGON_CLASSES), device=label_classes.device))
    cost = cfg.cls_weight * focal_class_cost(logits, label_classes, cfg.focal_alpha, cfg.focal_gamma)
    cost = cost + cfg.pts_weight * point_l1_cost(points, label_points, is_polygon)
    if cfg.dice_weight > 0:
        modes = _raster_modes(is_polygon.cpu().numpy())
        elem, labels = _render(points, modes, label_points, is_polygon, cfg)
        cost = cost + cfg.dice_weight * _dice(elem, labels, is_polygon, modes)
    return cost


def _check_batch(logits, points, sample, label_classes, label_points, sub_points, sub_source) -> None:
    if logits.ndim != 3 or points.ndim != 4 or points.shape[:2] != logits.shape[:2] or points.shape[3] != 2:
        raise ValueError(
            f"logits (P, Q, C) and points (P, Q, L, 2) expected, got {tuple(logits.shape)}, {tuple(points.shape)}"
        )
    if len(sample) != points.shape[0]:
        raise ValueError(f"sample must name one sample per problem ({points.shape[0]}), got {len(sample)}")
    if len(label_classes) != len(label_points):
        got = f"{len(label_classes)} and {len(label_points)}"
        raise ValueError(f"label_classes and label_points must be per sample (as many entries), got {got}")
    if len(sample) and not all(0 <= int(b) < len(label_classes) for b in sample):
        raise ValueError(f"sample entries must lie in 0..{len(label_classes) - 1}, got {list(sample)}")
    for b, (cls, pts) in enumerate(zip(label_classes, label_points)):
        if cls.ndim != 1 or pts.shape != (cls.shape[0], points.shape[2], 2):
            raise ValueError(
                f"label_classes[{b}] (G,) and label_points[{b}] (G, {points.shape[2]}, 2) expected, "
                f"got {tuple(cls.shape)}, {tuple(pts.shape)}"
            )
    if (sub_points is None) != (sub_source is None):
        raise ValueError("sub_points and sub_source go together (both None: one-to-one only)")
    if sub_points is not None:
        if sub_points.ndim != 3 or tuple(sub_points.shape[1:]) != (points.shape[2], 2):
            raise ValueError(f"sub_points must be (S, {points.shape[2]}, 2), got {tuple(sub_points.shape)}")
        if sub_source.shape != (sub_points.shape[0],):
            raise ValueError(f"sub_source must be ({sub_points.shape[0]},), got {tuple(sub_source.shape)}")


@dataclass(frozen=True)
class _Layout:
    """Host-side bookkeeping of a batch of problems: where each one's rows are."""

    counts: np.ndarray  # (P, Q) subsegments of each prediction
    sub_lo: np.ndarray  # (P,) first subsegment row of each problem (rows are grouped by problem)
    classes: list[np.ndarray]  # per sample (G_b,) int64 label classes
    label_lo: np.ndarray  # (B + 1,) offsets of each sample's labels in the concatenation


def _layout(p: int, q: int, num_classes: int, sub_source, label_classes, dev: torch.device) -> _Layout:
    """One device-to-host copy: the subsegments' owners and the label classes."""
    parts = ([] if sub_source is None else [sub_source.to(dev).long()]) + [c.to(dev).long() for c in label_classes]
    host = torch.cat(parts).cpu().numpy() if parts else np.zeros(0, np.int64)
    s = 0 if sub_source is None else int(sub_source.shape[0])
    source, rest = host[:s], host[s:]
    if s and (source.min() < 0 or source.max() >= p * q or np.any(np.diff(source) < 0)):
        raise ValueError(f"sub_source must be non-decreasing prediction indices in 0..{p * q - 1}")
    if rest.size and (rest.min() < 0 or rest.max() >= num_classes):
        raise ValueError(f"label_classes must lie in 0..{num_classes - 1}")
    sizes = [int(c.shape[0]) for c in label_classes]
    label_lo = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    counts = np.bincount(source, minlength=p * q).reshape(p, q)
    sub_lo = np.concatenate([[0], np.cumsum(counts.sum(1))[:-1]]).astype(np.int64)
    return _Layout(counts, sub_lo, [rest[label_lo[b] : label_lo[b + 1]] for b in range(len(sizes))], label_lo)


@torch.no_grad()
def build_problems(
    logits: torch.Tensor,
    points: torch.Tensor,
    sample: Sequence[int],
    label_classes: Sequence[torch.Tensor],
    label_points: Sequence[torch.Tensor],
    sub_points: torch.Tensor | None,
    sub_source: torch.Tensor | None,
    cfg: CostConfig,
    grid: BevGrid = BEV,
) -> list[AssignmentProblem]:
    """The AssignmentProblems of P (sample, decoder layer) pairs in one batched pass on the device.

    logits (P, Q, C), points (P, Q, L, 2): the predictions of each problem; sample (P,): the
    sample whose labels problem p uses; label_classes / label_points: per sample (G_b,) and
    (G_b, L, 2); sub_points (S, L, 2) with sub_source (S,) = p Q + i, non-decreasing: the
    subsegments of prediction i of problem p (mapping.geometry.split_by_mask over the P Q
    predictions), or both None (one-to-one only). The costs of every problem come from
    one soft-raster launch and a few launches per sample (each sample's predictions of
    all layers against its labels), and reach the host in one copy.
    """
    _check_batch(logits, points, sample, label_classes, label_points, sub_points, sub_source)
    dt = torch.float64 if points.dtype == torch.float64 else torch.float32
    dev = points.device
    p_count, q, n = points.shape[:3]
    lay = _layout(p_count, q, logits.shape[2], sub_source, label_classes, dev)
    used = set(int(b) for b in sample)
    present = [b for b in range(len(label_classes)) if len(lay.classes[b]) > 0 and b in used]
    rows, spans = _grouped_rows(sample, lay, q, present)
    if len(rows) == 0:
        return _unpack(np.zeros(0), sample, lay, q)
    with torch.autocast(dev.type, enabled=False):
        e_pred = p_count * q
        subs = points.new_zeros((0, n, 2), dtype=dt) if sub_points is None else sub_points.to(device=dev, dtype=dt)
        source = torch.zeros(0, dtype=torch.long, device=dev) if sub_source is None else sub_source.to(dev).long()
        # one gather puts each sample's elements side by side: its costs are then views, not copies
        index = torch.from_numpy(rows).to(dev)
        elems = torch.cat([points.reshape(e_pred, n, 2).to(dt), subs])[index]
        flat_logits = logits.reshape(e_pred, -1).to(dt)
        focal = _focal_terms(torch.cat([flat_logits, flat_logits[source]])[index], cfg)  # (E, C)
        host_parts = _sample_costs(elems, focal, spans, present, label_points, lay, cfg, grid)
    flat = torch.cat(host_parts).double().cpu().numpy()  # one transfer
    return _unpack(flat, sample, lay, q)


def _focal_terms(logits: torch.Tensor, cfg: CostConfig) -> torch.Tensor:
    """(E, C) focal_class_cost of every element against every class."""
    every_class = torch.arange(logits.shape[1], device=logits.device)
    return focal_class_cost(logits, every_class, cfg.focal_alpha, cfg.focal_gamma)


def _grouped_rows(sample, lay: _Layout, q: int, present: list[int]) -> tuple[np.ndarray, dict]:
    """Rows into [P Q predictions | S subsegments], grouped by sample (each problem's Q predictions,
    then its subsegments, problems in order), and per sample (lo, hi, subsegment positions in lo..hi)."""
    e_pred = len(sample) * q
    rows, spans, pos = [], {}, 0
    for b in present:
        lo, sub = pos, []
        for p in (p for p, s in enumerate(sample) if s == b):
            k = int(lay.counts[p].sum())
            rows += [p * q + np.arange(q), e_pred + lay.sub_lo[p] + np.arange(k)]
            sub.append(pos - lo + q + np.arange(k))
            pos += q + k
        spans[b] = (lo, pos, np.concatenate(sub))
    return (np.concatenate(rows) if rows else np.zeros(0, np.int64)), spans


def _sample_costs(elems, focal, spans, present, label_points, lay: _Layout, cfg, grid):
    """Per sample with labels: the (rows, G_b) c_o2o of its problems' elements and (S_b, G_b) overlap distances."""
    dev, dt = elems.device, elems.dtype
    labels = torch.cat([label_points[b].to(device=dev, dtype=dt) for b in present])
    classes_host = np.concatenate([lay.classes[b] for b in present])
    classes = torch.from_numpy(classes_host).to(dev)
    poly_host = np.isin(classes_host, sorted(POLYGON_CLASSES))
    is_poly = torch.from_numpy(poly_host).to(dev)
    perms, valid = permutations_torch(labels, is_poly)
    if cfg.dice_weight > 0:
        elem_r, label_r = _render(elems, _raster_modes(poly_host), labels, is_poly, cfg)
    out, g_lo = [], 0
    for b in present:
        lo, hi, sub = spans[b]
        ls = slice(g_lo, g_lo + len(lay.classes[b]))
        g_lo = ls.stop
        cost = cfg.cls_weight * focal[lo:hi][:, classes[ls]]
        cost = cost + cfg.pts_weight * _point_l1(elems[lo:hi], perms[ls], valid[ls])
        if cfg.dice_weight > 0:
            modes = _raster_modes(poly_host[ls])
            cost = cost + cfg.dice_weight * _dice({m: elem_r[m][lo:hi] for m in modes}, label_r[ls], is_poly[ls], modes)
        sub_elems = elems[lo:hi][torch.from_numpy(sub).to(dev)]
        out += [cost.flatten(), overlap_distance(sub_elems, labels[ls], grid).flatten()]
    return out


def _unpack(flat: np.ndarray, sample, lay: _Layout, q: int) -> list[AssignmentProblem]:
    """Host matrices of every problem from the flat copy (the order _sample_costs wrote it in)."""
    problems: list[AssignmentProblem | None] = [None] * len(sample)
    pos = 0
    for b in range(len(lay.classes)):
        members = [p for p, s in enumerate(sample) if s == b]
        if not members:
            continue
        g = len(lay.classes[b])
        n_rows = sum(q + int(lay.counts[p].sum()) for p in members)
        cost = flat[pos : pos + n_rows * g].reshape(n_rows, g) if g else np.zeros((n_rows, 0))
        pos += n_rows * g
        n_sub = n_rows - q * len(members)
        dist = flat[pos : pos + n_sub * g].reshape(n_sub, g) if g else np.zeros((n_sub, 0))
        pos += n_sub * g
        r = d = 0
        for p in members:
            s = int(lay.counts[p].sum())
            problems[p] = AssignmentProblem(
                o2o_cost=cost[r : r + q],
                label_classes=lay.classes[b].astype(np.int64),
                sub_owner=np.repeat(np.arange(q), lay.counts[p]).astype(np.int64),
                sub_cost=cost[r + q : r + q + s],
                sub_distance=dist[d : d + s],
            )
            r, d = r + q + s, d + s
    assert pos == flat.size
    return problems


def build_problem(
    logits: torch.Tensor,
    points: torch.Tensor,
    label_classes: torch.Tensor,
    label_points: torch.Tensor,
    subsegments: MaskSplit | Sequence | None,
    cfg: CostConfig,
    grid: BevGrid = BEV,
) -> AssignmentProblem:
    """The AssignmentProblem of one sample and decoder layer (subsegments None: plain one-to-one).

    logits (Q, C), points (Q, L, 2), label_classes (G,), label_points (G, L, 2); build_problems
    does many at once.
    """
    if logits.ndim != 2 or points.ndim != 3 or points.shape[0] != logits.shape[0] or points.shape[2] != 2:
        raise ValueError(
            f"logits (Q, C) and points (Q, L, 2) expected, got {tuple(logits.shape)}, {tuple(points.shape)}"
        )
    q, n = points.shape[:2]
    if isinstance(subsegments, MaskSplit):
        if subsegments.num_pieces.shape != (q,):
            raise ValueError(f"subsegments must split the {q} predictions, got {tuple(subsegments.num_pieces.shape)}")
    elif subsegments is not None and len(subsegments) != q:
        raise ValueError(f"subsegments must have one entry per prediction ({q}), got {len(subsegments)}")
    subs, owner = stack_subsegments([] if subsegments is None else subsegments, n, points)
    args = (logits[None], points[None], [0], [label_classes], [label_points], subs, owner, cfg, grid)
    return build_problems(*args)[0]
