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

`build_problem` evaluates everything for one sample (one decoder layer) in a few batched
launches and moves the matrices to the host once, as an AssignmentProblem.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mapping.conventions import BEV, DICE_COST_SHAPE, POLYGON_CLASSES, BevGrid
from mapping.geometry import MaskSplit, permutations_torch
from mapping.train.losses_raster import render_elements


def _tuple(obj: object, name: str) -> None:
    value = getattr(obj, name)
    if isinstance(value, list):
        object.__setattr__(obj, name, tuple(value))


@dataclass
class CostConfig:
    """Weights and raster settings of c_o2o (REFERENCE: focal 2, point L1 1, Dice 10 on 64 x 128)."""

    cls_weight: float = 2.0
    pts_weight: float = 1.0
    dice_weight: float = 10.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    dice_shape: tuple[int, int] = DICE_COST_SHAPE  # (rows along x, cols along y)
    tau_line: float = 2.0  # squared pixels of dice_shape
    tau_polygon: float = 4.0

    def __post_init__(self) -> None:
        _tuple(self, "dice_shape")
        if len(self.dice_shape) != 2 or min(self.dice_shape) < 1:
            raise ValueError(f"cost.dice_shape must be (H, W) >= 1, got {self.dice_shape}")
        for name in ("cls_weight", "pts_weight", "dice_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"cost.{name} must be >= 0, got {getattr(self, name)}")
        if not (self.tau_line > 0 and self.tau_polygon > 0):
            raise ValueError(f"cost.tau_line / tau_polygon must be > 0, got {self.tau_line}, {self.tau_polygon}")


@dataclass(frozen=True)
class AssignmentProblem:
    """Host-side costs of one sample and decoder layer; the input of mapping.train.assign."""

    o2o_cost: np.ndarray  # (Q, G) float64 c_o2o(q_i, g_j), the mask ignored
    label_classes: np.ndarray  # (G,) int64 map class of each label
    sub_owner: np.ndarray  # (S,) int64 prediction of each subsegment, non-decreasing
    sub_cost: np.ndarray  # (S, G) float64 c_o2o(s, g_j) of every subsegment
    sub_distance: np.ndarray  # (S, G) float64 metres, overlap_distance (spatial plausibility)

    def __post_init__(self) -> None:
        q, g = self.o2o_cost.shape
        s = self.sub_owner.shape[0]
        if self.label_classes.shape != (g,):
            raise ValueError(f"label_classes must be ({g},), got {self.label_classes.shape}")
        for name in ("sub_cost", "sub_distance"):
            if getattr(self, name).shape != (s, g):
                raise ValueError(f"{name} must be ({s}, {g}), got {getattr(self, name).shape}")
        for name in ("o2o_cost", "sub_cost"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"{name} must be finite")
        if s and (self.sub_owner.min() < 0 or self.sub_owner.max() >= q or np.any(np.diff(self.sub_owner) < 0)):
            raise ValueError(f"sub_owner must be non-decreasing prediction indices in 0..{q - 1}")

    @property
    def num_predictions(self) -> int:
        return int(self.o2o_cost.shape[0])

    @property
    def num_labels(self) -> int:
        return int(self.o2o_cost.shape[1])

    def subsegment_counts(self) -> np.ndarray:
        """(Q,) number of subsegments of each prediction."""
        return np.bincount(self.sub_owner, minlength=self.num_predictions)


def focal_class_cost(logits: torch.Tensor, label_classes: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """(Q, G) MapTR FocalLossCost: positive minus negative focal term of each label's class."""
    p = logits.sigmoid()
    eps = 1e-12
    neg = -(1 - p + eps).log() * (1 - alpha) * p.pow(gamma)
    pos = -(p + eps).log() * alpha * (1 - p).pow(gamma)
    return (pos - neg)[:, label_classes]


def point_l1_cost(points: torch.Tensor, label_points: torch.Tensor, is_polygon: torch.Tensor) -> torch.Tensor:
    """(Q, G) min over the label's permutations (mapping.geometry) of the L1 distance summed over points and coords."""
    g, n, _ = label_points.shape
    perms, valid = permutations_torch(label_points, is_polygon)  # (G, K, L, 2), (G, K)
    k = perms.shape[1]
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


def _raster_costs(
    points: torch.Tensor, label_points: torch.Tensor, label_is_polygon: torch.Tensor, cfg: CostConfig
) -> torch.Tensor:
    """(E, G) Dice cost with each element rendered in the mode of the label it is compared to."""
    e = points.shape[0]
    modes = [m for m in (False, True) if bool((label_is_polygon == m).any())]  # only the modes some label needs
    elem_modes = torch.cat([torch.full((e,), m, dtype=torch.bool) for m in modes]).to(points.device)
    rasters = render_elements(
        torch.cat([points] * len(modes) + [label_points]),
        torch.cat([elem_modes, label_is_polygon]),
        cfg.dice_shape,
        cfg.tau_line,
        cfg.tau_polygon,
    ).flatten(1)
    labels = rasters[len(modes) * e :]
    by_mode = {m: dice_cost(rasters[k * e : (k + 1) * e], labels) for k, m in enumerate(modes)}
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
        cost = cost + cfg.dice_weight * _raster_costs(points, label_points, is_polygon, cfg)
    return cost


def _check(logits, points, label_classes, label_points) -> None:
    if logits.ndim != 2 or points.ndim != 3 or points.shape[0] != logits.shape[0] or points.shape[2] != 2:
        raise ValueError(
            f"logits (Q, C) and points (Q, L, 2) expected, got {tuple(logits.shape)}, {tuple(points.shape)}"
        )
    if label_classes.ndim != 1 or label_points.shape != (label_classes.shape[0], points.shape[1], 2):
        raise ValueError(
            f"label_classes (G,) and label_points (G, {points.shape[1]}, 2) expected, "
            f"got {tuple(label_classes.shape)}, {tuple(label_points.shape)}"
        )
    if label_classes.numel() and (int(label_classes.min()) < 0 or int(label_classes.max()) >= logits.shape[1]):
        raise ValueError(f"label_classes must lie in 0..{logits.shape[1] - 1}")


@torch.no_grad()
def build_problem(
    logits: torch.Tensor,
    points: torch.Tensor,
    label_classes: torch.Tensor,
    label_points: torch.Tensor,
    subsegments: MaskSplit | Sequence | None,
    cfg: CostConfig,
    grid: BevGrid = BEV,
) -> AssignmentProblem:
    """The AssignmentProblem of one sample and decoder layer (subsegments None: plain one-to-one)."""
    _check(logits, points, label_classes, label_points)
    dt = torch.float64 if points.dtype == torch.float64 else torch.float32
    logits, points, label_points = logits.to(dt), points.to(dt), label_points.to(dt)
    q, n = points.shape[:2]
    if isinstance(subsegments, MaskSplit):
        if subsegments.num_pieces.shape != (q,):
            raise ValueError(f"subsegments must split the {q} predictions, got {tuple(subsegments.num_pieces.shape)}")
    elif subsegments is not None and len(subsegments) != q:
        raise ValueError(f"subsegments must have one entry per prediction ({q}), got {len(subsegments)}")
    subs, owner = stack_subsegments([] if subsegments is None else subsegments, n, points)
    g = label_classes.shape[0]
    if g == 0:
        empty = np.zeros((len(owner), 0))
        return AssignmentProblem(np.zeros((q, 0)), np.zeros(0, np.int64), owner.cpu().numpy(), empty, empty.copy())
    label_classes = label_classes.long()
    elements = torch.cat([points, subs])
    cost = element_costs(torch.cat([logits, logits[owner]]), elements, label_classes, label_points, cfg)
    dist = overlap_distance(subs, label_points, grid)
    host = torch.cat([cost, dist]).double().cpu().numpy()  # one transfer
    s = subs.shape[0]
    return AssignmentProblem(
        o2o_cost=host[:q],
        label_classes=label_classes.cpu().numpy().astype(np.int64),
        sub_owner=owner.cpu().numpy().astype(np.int64),
        sub_cost=host[q : q + s],
        sub_distance=host[q + s :],
    )
