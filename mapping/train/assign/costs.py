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
from mapping.geometry import MaskSplit, permutations_torch, polygon_class_ids
from mapping.train.assign.config import CostConfig
from mapping.train.assign.problem import AssignmentProblem, ProblemBatch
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


def _check_batch(logits, points, sample, label_classes, label_points, split) -> None:
    if logits.ndim != 3 or points.ndim != 4 or points.shape[:2] != logits.shape[:2] or points.shape[3] != 2:
        raise ValueError(
            f"logits (P, Q, C) and points (P, Q, L, 2) expected, got {tuple(logits.shape)}, {tuple(points.shape)}"
        )
    if sample.shape != (points.shape[0],):
        raise ValueError(f"sample must name one sample per problem ({points.shape[0]}), got {tuple(sample.shape)}")
    b, n = label_classes.shape[0], points.shape[2]
    if label_classes.ndim != 2 or tuple(label_points.shape) != (b, label_classes.shape[1], n, 2):
        raise ValueError(
            f"label_classes (B, G) and label_points (B, G, {n}, 2) expected, "
            f"got {tuple(label_classes.shape)}, {tuple(label_points.shape)}"
        )
    if split is not None:
        m = points.shape[0] * points.shape[1]
        if split.num_pieces.shape != (m,) or tuple(split.points.shape[1:]) != (n, 2):
            raise ValueError(
                f"split must cut the P Q = {m} predictions into ({n}, 2) pieces, got num_pieces "
                f"{tuple(split.num_pieces.shape)} and points {tuple(split.points.shape)}"
            )


def _metres(uv: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """Normalised (u, v) -> metres from the range's corner (scale only; no host-to-device copy)."""
    return torch.stack([uv[..., 0] * (grid.x_range[1] - grid.x_range[0]), uv[..., 1] * (grid.y_range[1] - grid.y_range[0])], -1)


def _slots(split: MaskSplit, p: int, q: int, k: int, dt: torch.dtype):
    """The pieces of predictions with 2..k of them in k slots each: (P, Q, k, L, 2) points, (P, Q, k) filled,
    and each piece's flat slot (P Q k = a dump slot for pieces outside the slots)."""
    count = split.num_pieces.view(p, q)
    src = split.source.long()
    start = torch.cumsum(split.num_pieces, 0) - split.num_pieces
    rank = torch.arange(src.shape[0], device=src.device) - start[src]
    ok = ((count >= 2) & (count <= k)).view(-1)[src] & (rank < k)
    where = torch.where(ok, src * k + rank, torch.full_like(src, p * q * k))
    n = split.points.shape[1]
    pts = split.points.new_zeros((p * q * k + 1, n, 2), dtype=dt).index_copy_(0, where, split.points.to(dt))
    filled = (torch.arange(k, device=src.device) < count[..., None]) & ((count >= 2) & (count <= k))[..., None]
    return pts[:-1].view(p, q, k, n, 2), filled, where


def _overlap_by_piece(pieces: torch.Tensor, labels: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """(S, G) overlap_distance of each piece (S, L, 2) against its own labels (S, G, L, 2), metres."""
    s, n, _ = pieces.shape
    g = labels.shape[1]
    d = torch.cdist(_metres(pieces, grid), _metres(labels, grid).reshape(s, g * n, 2)).view(s, n, g, n)
    return torch.minimum(d.min(3).values.mean(1), d.min(1).values.mean(2))


def _dice_by_problem(elems, labels, label_is_polygon) -> torch.Tensor:
    """(P, E, G) Dice cost of rasters elems {False: (P, E, N) polyline, True: polygon} against labels (P, G, N),
    each element rendered in the mode of the label it is compared to."""
    lab2 = (labels * labels).sum(-1)[:, None, :]
    by_mode = {}
    for mode, e in elems.items():
        num = 2 * torch.bmm(e, labels.transpose(1, 2))
        by_mode[mode] = 1 - num / ((e * e).sum(-1)[..., None] + lab2 + 1e-4)  # dice_cost's eps
    return torch.where(label_is_polygon[:, None, :], by_mode[True], by_mode[False])


@torch.no_grad()
def problem_batch(
    logits: torch.Tensor,
    points: torch.Tensor,
    sample: torch.Tensor,
    label_classes: torch.Tensor,
    label_points: torch.Tensor,
    split: MaskSplit | None,
    cfg: CostConfig,
    slots: int,
    grid: BevGrid = BEV,
) -> ProblemBatch:
    """The costs of P (sample, decoder layer) problems as a ProblemBatch, on the predictions' device.

    logits (P, Q, C), points (P, Q, L, 2): each problem's predictions; sample (P,) int64: the
    sample whose labels problem p uses; label_classes (B, G) int64 (-1 = padding, labels
    first) and label_points (B, G, L, 2): the labels of every sample (a Batch's); split: the
    observed pieces of the P Q predictions (flattened p Q + i: split_by_mask over
    points.reshape(P Q, L, 2)), or None (one-to-one only; no slots). Static shapes and no
    host synchronisation: the soft rasters of every prediction (in both raster modes), of
    the slot pieces (padding switched off) and of the labels come from one launch.
    """
    _check_batch(logits, points, sample, label_classes, label_points, split)
    dev = points.device
    dt = torch.float64 if points.dtype == torch.float64 else torch.float32
    p, q, n = points.shape[:3]
    k = slots if split is not None else 0
    sample = sample.to(dev).long()
    if label_classes.shape[1] == 0 or p == 0:  # no labels anywhere: empty cost matrices
        z = torch.zeros((p, q, 0), dtype=torch.float64, device=dev)
        count = split.num_pieces.view(p, q).long() if split is not None else torch.zeros((p, q), dtype=torch.long, device=dev)
        cls = torch.zeros((p, 0), dtype=torch.long, device=dev)
        return ProblemBatch(z, cls, count, z.new_zeros((p, q, k, 0)), z.new_zeros((p, q, k, 0)), logits.shape[-1])
    with torch.autocast(dev.type, enabled=False):
        classes = label_classes.to(dev).long()
        valid_b = classes >= 0
        poly_b = torch.isin(classes, polygon_class_ids(dev)) & valid_b
        labels_b = label_points.to(device=dev, dtype=dt)
        b, g = classes.shape
        cls_p, poly_p = classes[sample], poly_b[sample]
        gather_cls = cls_p.clamp(min=0)[:, None, :]
        pts = points.to(dt)
        focal = _focal_terms(logits.to(dt).reshape(p * q, -1), cfg).view(p, q, -1)
        cls_cost = cfg.cls_weight * torch.gather(focal, 2, gather_cls.expand(p, q, g))  # (P, Q, G)
        perms, perm_ok = permutations_torch(labels_b.reshape(b * g, n, 2), poly_b.reshape(-1))
        kp = perms.shape[1]
        perms = perms.reshape(b, g * kp, 2 * n)[sample]
        perm_ok = perm_ok.view(b, g, kp)[sample]

        def l1(e: torch.Tensor) -> torch.Tensor:  # (P, E, L, 2) -> (P, E, G)
            d = torch.cdist(e.reshape(p, e.shape[1], 2 * n), perms, p=1).view(p, e.shape[1], g, kp)
            return d.masked_fill(~perm_ok[:, None], float("inf")).min(-1).values

        o2o = cls_cost + cfg.pts_weight * l1(pts)
        if k:
            slot_pts, filled, where = _slots(split, p, q, k, dt)
            sub = cls_cost[:, :, None, :] + cfg.pts_weight * l1(slot_pts.reshape(p, q * k, n, 2)).view(p, q, k, g)
            pieces = split.points.to(dt)
            piece_sample = sample[split.source.long() // q]
            dist = _overlap_by_piece(pieces, labels_b[piece_sample], grid) if len(pieces) else pieces.new_zeros((0, g))
            dist = dist.new_full((p * q * k + 1, g), float("inf")).index_copy_(0, where, dist)[:-1]  # to the slots
        else:
            slot_pts = pts.new_zeros((p, q, 0, n, 2))
            filled = torch.zeros((p, q, 0), dtype=torch.bool, device=dev)
            sub, dist = pts.new_zeros((p, q, 0, g)), pts.new_zeros((p, q, 0, g))
        if cfg.dice_weight > 0:
            e_pred, e_slot = p * q, p * q * k
            flat_slots = slot_pts.reshape(e_slot, n, 2)
            on, slot_on = torch.ones(e_pred, dtype=torch.bool, device=dev), filled.reshape(-1)
            rasters = render_elements(
                torch.cat([pts.reshape(e_pred, n, 2)] * 2 + [flat_slots] * 2 + [labels_b.reshape(b * g, n, 2)]),
                torch.cat([~on, on, torch.zeros_like(slot_on), torch.ones_like(slot_on), poly_b.reshape(-1)]),
                cfg.dice_shape, cfg.tau_line, cfg.tau_polygon,
                active=torch.cat([on, on, slot_on, slot_on, valid_b.reshape(-1)]),
            ).flatten(1)  # both raster modes of every prediction and slot; padding switched off
            cut = [e_pred, e_pred, e_slot, e_slot, b * g]
            r_line, r_poly, s_line, s_poly, r_lab = rasters.split(cut)
            lab = r_lab.view(b, g, -1)[sample]
            o2o = o2o + cfg.dice_weight * _dice_by_problem(
                {False: r_line.view(p, q, -1), True: r_poly.view(p, q, -1)}, lab, poly_p
            )
            if k:
                d = _dice_by_problem({False: s_line.view(p, q * k, -1), True: s_poly.view(p, q * k, -1)}, lab, poly_p)
                sub = sub + cfg.dice_weight * d.view(p, q, k, g)
        valid_p = (cls_p >= 0)[:, None, :]
        o2o = torch.where(valid_p, o2o, torch.zeros_like(o2o))
        fill_g = filled[..., None] & valid_p[:, :, None, :]
        sub = torch.where(fill_g, sub, torch.zeros_like(sub))
        dist = torch.where(fill_g, dist.view(p, q, k, g) if k else dist, torch.full_like(sub, float("inf")))
    count = split.num_pieces.view(p, q).long() if split is not None else torch.zeros((p, q), dtype=torch.long, device=dev)
    return ProblemBatch(o2o.double(), cls_p, count, sub.double(), dist.double(), logits.shape[-1])


def _focal_terms(logits: torch.Tensor, cfg: CostConfig) -> torch.Tensor:
    """(E, C) focal_class_cost of every element against every class."""
    every_class = torch.arange(logits.shape[1], device=logits.device)
    return focal_class_cost(logits, every_class, cfg.focal_alpha, cfg.focal_gamma)


def pad_labels(
    label_classes: Sequence[torch.Tensor], label_points: Sequence[torch.Tensor], num_points: int, like: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample (G_b,) classes and (G_b, L, 2) points -> (B, G) (-1 padded) and (B, G, L, 2), as collate pads."""
    if len(label_classes) != len(label_points):
        got = f"{len(label_classes)} and {len(label_points)}"
        raise ValueError(f"label_classes and label_points must be per sample (as many entries), got {got}")
    g = max([int(c.shape[0]) for c in label_classes] + [0])
    classes = torch.full((len(label_classes), g), -1, dtype=torch.long, device=like.device)
    points = like.new_zeros((len(label_classes), g, num_points, 2))
    for b, (cls, pts) in enumerate(zip(label_classes, label_points)):
        if cls.ndim != 1 or tuple(pts.shape) != (cls.shape[0], num_points, 2):
            raise ValueError(
                f"label_classes[{b}] (G,) and label_points[{b}] (G, {num_points}, 2) expected, "
                f"got {tuple(cls.shape)}, {tuple(pts.shape)}"
            )
        classes[b, : cls.shape[0]], points[b, : cls.shape[0]] = cls.to(like.device), pts.to(like)
    return classes, points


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
    slots: int = 4,
) -> list[AssignmentProblem]:
    """problem_batch as host AssignmentProblems (ProblemBatch.to_problems): labels per sample, unpadded;
    sub_points (S, L, 2) with sub_source (S,) = p Q + i, non-decreasing (the subsegments of
    prediction i of problem p), or both None."""
    if (sub_points is None) != (sub_source is None):
        raise ValueError("sub_points and sub_source go together (both None: one-to-one only)")
    if logits.ndim != 3 or points.ndim != 4:
        raise ValueError(f"logits (P, Q, C) and points (P, Q, L, 2) expected, got {tuple(logits.shape)}, {tuple(points.shape)}")
    p, q, n = points.shape[:3]
    if len(sample) and not all(0 <= int(b) < len(label_classes) for b in sample):
        raise ValueError(f"sample entries must lie in 0..{len(label_classes) - 1}, got {list(sample)}")
    classes, lab_pts = pad_labels(label_classes, label_points, n, points)
    valid = classes[classes >= 0]
    if len(valid) and int(valid.max()) >= logits.shape[2]:
        raise ValueError(f"label_classes must lie in 0..{logits.shape[2] - 1}")
    split = None
    if sub_points is not None:
        if sub_points.ndim != 3 or tuple(sub_points.shape[1:]) != (n, 2):
            raise ValueError(f"sub_points must be (S, {n}, 2), got {tuple(sub_points.shape)}")
        if sub_source.shape != (sub_points.shape[0],):
            raise ValueError(f"sub_source must be ({sub_points.shape[0]},), got {tuple(sub_source.shape)}")
        source = sub_source.to(points.device).long()
        if len(source) and (int(source.min()) < 0 or int(source.max()) >= p * q or bool((source.diff() < 0).any())):
            raise ValueError(f"sub_source must be non-decreasing prediction indices in 0..{p * q - 1}")
        pieces = torch.zeros(p * q, dtype=torch.long, device=points.device).index_add_(0, source, torch.ones_like(source))
        closed = torch.zeros(len(source), dtype=torch.bool, device=points.device)
        split = MaskSplit(sub_points.to(points), source, closed, pieces, pieces == 0)
    index = torch.tensor([int(b) for b in sample], dtype=torch.long, device=points.device)
    return problem_batch(logits, points, index, classes, lab_pts, split, cfg, slots, grid).to_problems()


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
    subs, owner = (None, None) if subsegments is None else stack_subsegments(subsegments, n, points)
    return build_problems(logits[None], points[None], [0], [label_classes], [label_points], subs, owner, cfg, grid)[0]
