"""Training losses of the online map model (MapTRv2, MapVR, and the paper's mask-aware variants).

Per decoder layer, given that layer's matchings (mapping.train.assign.matching), with N_pos the
number of matched predictions in the batch (averaged over processes under DDP, >= 1):
- cls: sigmoid focal loss (alpha 0.25, gamma 2) over every prediction and class, the
  target one-hot of the class of its assigned label(s), summed / N_pos. With
  cls_exclude_masked, predictions that are fully masked and not matched one-to-one drop out.
- pts: L1 between a one-to-one matched prediction and its label in the label's best
  permutation (polyline: 2 directions; polygon: every start in both directions), summed
  over points and coordinates, / N_pos. Coordinates are the normalised (u, v).
- dir, mode "target" (MapTR): 1 - cos between the prediction's and the permuted label's
  edge vectors in metres, summed over edges, / N_pos (one-to-one matches).
  mode "self" (MapVR's self-supervised one): 1 - cos between consecutive edges of
  every matched prediction, summed, / N_pos.
- dice: MapVR's rendered Dice of every matched prediction against the union of its
  labels, over observed cells of Batch.bev_mask (mapping.train.losses_raster), / N_pos;
  without dice_masked over every cell (a pseudo-label's unobserved cells count as empty).
Once per batch: BEV seg BCE (pos_weight 4; with bev_masked only over observed cells),
PV seg BCE over valid cells, depth cross-entropy over cells with a LiDAR target.
Every term is computed in float32 and reported weighted.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from mapping.conventions import BEV
from mapping.geometry import permutations_torch, polygon_class_ids
from mapping.model.model import MapOutputs
from mapping.train.config import LossConfig
from mapping.train.dataset import Batch
from mapping.train.assign.matching import Matching, Matchings
from mapping.train.losses_raster import masked_dice_loss, render_elements

_EXTENT = (BEV.x_range[1] - BEV.x_range[0], BEV.y_range[1] - BEV.y_range[0])  # metres per unit of (u, v)


@dataclass(frozen=True)
class LayerLosses:
    """The map losses of one decoder layer, weighted (scalars)."""

    cls: torch.Tensor
    pts: torch.Tensor
    dir: torch.Tensor | None  # None: train.loss.dir_weight = 0
    dice: torch.Tensor | None  # None: train.loss.dice_weight = 0

    def named(self) -> dict[str, torch.Tensor]:
        out = {"cls": self.cls, "pts": self.pts, "dir": self.dir, "dice": self.dice}
        return {k: v for k, v in out.items() if v is not None}


@dataclass(frozen=True)
class Losses:
    """Every training loss of a step, weighted; `total` is their sum (differentiable)."""

    total: torch.Tensor  # scalar
    layers: tuple[LayerLosses, ...]  # per decoder layer
    bev_seg: torch.Tensor | None  # None: the term is off (weight 0)
    pv_seg: torch.Tensor | None
    depth: torch.Tensor | None

    @property
    def terms(self) -> dict[str, torch.Tensor]:
        """Detached scalars by log name: loss, each layer's terms as d<k>.<name>, the last layer's also
        under their bare names (cls, pts, ...), and bev_seg / pv_seg / depth (the report's and TensorBoard's keys)."""
        out = {"loss": self.total.detach()}
        for k, layer in enumerate(self.layers):
            out.update({f"d{k}.{name}": v.detach() for name, v in layer.named().items()})
        if self.layers:
            out.update({name: v.detach() for name, v in self.layers[-1].named().items()})
        aux = {"bev_seg": self.bev_seg, "pv_seg": self.pv_seg, "depth": self.depth}
        out.update({k: v.detach() for k, v in aux.items() if v is not None})
        return out

    def stacked(self) -> tuple[tuple[str, ...], torch.Tensor]:
        """terms as (names, one detached 1-D tensor): a training loop sums these on the device, no host sync."""
        terms = self.terms
        return tuple(terms), torch.stack([v.float() for v in terms.values()])


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Elementwise focal loss (Lin et al.) of sigmoid logits against 0/1 targets."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return alpha_t * (1 - p_t).pow(gamma) * ce


def best_permutation(
    pred: torch.Tensor, target: torch.Tensor, closed: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(P,) min over the target's permutations of sum |pred - perm|_1 and (P, L, 2) that permutation."""
    perms, valid = permutations_torch(target, closed)  # (P, K, L, 2), (P, K)
    l1 = (pred[:, None] - perms).abs().sum((-1, -2))
    l1 = torch.where(valid, l1, torch.full_like(l1, float("inf")))
    best = l1.detach().argmin(1)
    rows = torch.arange(pred.shape[0], device=pred.device)
    return l1[rows, best], perms[rows, best]


def _metres(uv: torch.Tensor) -> torch.Tensor:
    return torch.stack([uv[..., 0] * _EXTENT[0], uv[..., 1] * _EXTENT[1]], -1)  # edge vectors only: the offset cancels


def direction_loss_target(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(P,) MapTR's PtsDirCosLoss: sum over edges of 1 - cos(pred edge, target edge), metres."""
    dp, dt = torch.diff(_metres(pred), dim=1), torch.diff(_metres(target), dim=1)
    return (1 - F.cosine_similarity(dp, dt, dim=-1)).sum(-1)


def direction_loss_self(pred: torch.Tensor) -> torch.Tensor:
    """(P,) MapVR's self-supervised direction loss: sum over consecutive edges of 1 - cos."""
    d = torch.diff(_metres(pred), dim=1)
    return (1 - F.cosine_similarity(d[:, 1:], d[:, :-1], dim=-1)).sum(-1)


def masked_bce(logits: torch.Tensor, targets: torch.Tensor, valid: torch.Tensor, pos_weight: float) -> torch.Tensor:
    """BCE with logits (pos_weight) averaged over the valid cells; valid broadcasts over the channel dim -3."""
    if logits.shape != targets.shape:
        raise ValueError(f"seg logits {tuple(logits.shape)} and targets {tuple(targets.shape)} differ in shape")
    w = valid.to(logits.dtype).unsqueeze(-3).expand_as(logits)
    pos = torch.full((1,), float(pos_weight), dtype=logits.dtype, device=logits.device)  # no host-to-device copy
    loss = F.binary_cross_entropy_with_logits(logits, targets, pos_weight=pos, reduction="none")
    return (loss * w).sum() / w.sum().clamp(min=1.0)


def depth_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of (B, N, D, h, w) depth logits against (B, N, h, w) bins; -1 ignored; mean over targets."""
    if logits.shape[:2] + logits.shape[3:] != target.shape:
        raise ValueError(f"depth logits {tuple(logits.shape)} do not match depth targets {tuple(target.shape)}")
    ce = F.cross_entropy(logits.flatten(0, 1), target.flatten(0, 1), ignore_index=-1, reduction="sum")
    return ce / (target >= 0).sum().clamp(min=1)


def _resized_mask(mask: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    """(..., h, w) bool mask -> (..., H, W) float 0/1 at `shape` (bilinear, then >= 0.5)."""
    if tuple(mask.shape[-2:]) == tuple(shape):
        return mask.float()
    lead = mask.shape[:-2]
    m = F.interpolate(mask.reshape(-1, 1, *mask.shape[-2:]).float(), size=shape, mode="bilinear", align_corners=False)
    return (m >= 0.5).float().reshape(*lead, *shape)


class MapCriterion:
    """All training losses; `reduce_mean` averages N_pos over processes (None: single process).

    Matchings come as tensors (mapping.train.assign.matching.Matchings) and every term is
    computed with static shapes over all predictions (masked where unmatched), so a step
    needs no host synchronisation; [layer][sample] lists of host Matching records (tests)
    are converted first.
    """

    def __init__(self, cfg: LossConfig, reduce_mean: Callable[[torch.Tensor], torch.Tensor] | None = None):
        self.cfg = cfg
        self.reduce_mean = reduce_mean

    def __call__(self, outputs: MapOutputs, batch: Batch, matchings: Matchings | Sequence[Sequence[Matching]]) -> Losses:
        if len(matchings) != outputs.num_layers:
            layers, got = outputs.num_layers, len(matchings)
            raise ValueError(f"matchings must have one entry per decoder layer ({layers}), got {got}")
        if not isinstance(matchings, Matchings):
            slots = max([len(js) for row in matchings for m in row for js in m.result.o2m] + [0])
            matchings = Matchings.from_results(matchings, batch.label_classes.shape[1], slots, outputs.points.device)
        c = self.cfg
        num_pos = self._num_pos(matchings.first >= 0)
        layers = self._map_losses(outputs, batch, matchings, num_pos)
        bev_valid = batch.bev_seg_valid if c.bev_masked else torch.ones_like(batch.bev_seg_valid)
        bev = pv = depth = None
        if c.bev_weight > 0:
            bev = c.bev_weight * masked_bce(outputs.bev_seg.float(), batch.bev_seg, bev_valid, c.bev_pos_weight)
        if c.pv_weight > 0:
            pv = c.pv_weight * masked_bce(outputs.pv_seg.float(), batch.pv_seg, batch.pv_valid, c.pv_pos_weight)
        if c.depth_weight > 0:
            depth = c.depth_weight * depth_loss(outputs.depth_logits.float(), batch.depth)
        summed = [v for layer in layers for v in layer.named().values()] + [v for v in (bev, pv, depth) if v is not None]
        return Losses(torch.stack(summed).sum(), tuple(layers), bev, pv, depth)

    def _num_pos(self, matched: torch.Tensor) -> torch.Tensor:
        """(layers,) matched predictions of each layer over the batch (averaged over processes), >= 1."""
        n = matched.flatten(1).sum(1).float()
        if self.reduce_mean is not None:
            n = self.reduce_mean(n)
        return n.clamp(min=1.0)

    def _map_losses(self, outputs: MapOutputs, batch: Batch, m: Matchings, num_pos: torch.Tensor) -> list[LayerLosses]:
        """Focal, point, direction (and Dice) terms of every layer at once: (layers, B, Q) masks, no indexing by
        host lists."""
        c = self.cfg
        logits = outputs.cls_logits.float()  # (layers, B, Q, C)
        points = outputs.points.float()  # (layers, B, Q, L, 2)
        layers, bsz, q, ncls = logits.shape
        n = points.shape[3]
        g = batch.label_classes.shape[1]
        first, o2o = m.first, m.o2o
        matched, one = first >= 0, o2o >= 0
        classes = batch.label_classes[None].expand(layers, -1, -1)  # (layers, B, G)
        cls_of = torch.gather(classes, 2, first.clamp(min=0)) if g else torch.zeros_like(first)
        target = F.one_hot(cls_of.clamp(min=0), ncls).to(logits.dtype) * matched[..., None]
        weight = torch.ones_like(matched, dtype=logits.dtype)
        if c.cls_exclude_masked:
            weight = weight * ~(m.fully_masked & ~one)
        focal = sigmoid_focal_loss(logits, target, c.focal_alpha, c.focal_gamma) * weight[..., None]
        cls = c.cls_weight * focal.flatten(1).sum(1) / num_pos
        flat_pts = points.reshape(-1, n, 2)
        if g:
            label_pts = batch.label_points.float()[None].expand(layers, -1, -1, -1, -1)
            at = o2o.clamp(min=0)[..., None, None].expand(-1, -1, -1, n, 2)
            tgt = torch.gather(label_pts, 2, at).reshape(-1, n, 2)
            closed = torch.isin(torch.gather(classes, 2, o2o.clamp(min=0)), polygon_class_ids(logits.device)).reshape(-1)
            l1, perm = best_permutation(flat_pts, tgt, closed)
        else:
            l1, perm = flat_pts.new_zeros(flat_pts.shape[0]), flat_pts
        on = one.reshape(-1)
        pts = c.pts_weight * torch.where(on, l1, 0.0).view(layers, -1).sum(1) / num_pos
        pts = pts + 0.0 * points.sum()  # keep the point branch in the graph without any match (DDP)
        d = None
        if c.dir_weight > 0:
            if c.dir_mode == "target":
                d = torch.where(on, direction_loss_target(flat_pts, perm), 0.0)
            else:
                d = torch.where(matched.reshape(-1), direction_loss_self(flat_pts), 0.0)
            d = c.dir_weight * d.view(layers, -1).sum(1) / num_pos
        dice = self._dice(outputs, batch, m) * c.dice_weight / num_pos if c.dice_weight > 0 else None
        return [LayerLosses(cls[k], pts[k], None if d is None else d[k], None if dice is None else dice[k])
                for k in range(layers)]  # fmt: skip

    def _dice(self, outputs: MapOutputs, batch: Batch, m: Matchings) -> torch.Tensor:
        """(layers,) summed masked Dice of every layer's matched queries against the union of their labels.

        All layers and samples in one pass with static shapes: the matched queries are packed
        (cumulative counts, no nonzero) into a buffer of L B min(Q, G) rows, an upper bound
        because every label goes to one query per (layer, sample); the rows past the count are
        switched off in the raster (no work, no gradient). The labels (the padded B G rows of
        the batch) are rendered once; each matched query's target is the max over its labels
        (scatter_reduce over the (query, label) pairs, at most L B G of them)."""
        c = self.cfg
        points = outputs.points
        layers, bsz, q, n = points.shape[:4]
        g = batch.label_classes.shape[1]
        dev = points.device
        if g == 0:
            return points.new_zeros(layers, dtype=torch.float32)
        matched = (m.first >= 0).reshape(-1)
        rows = layers * bsz * min(q, g)
        rank = torch.cumsum(matched, 0) - 1
        flat = torch.arange(matched.shape[0], device=dev)
        pos = torch.zeros(rows + 1, dtype=torch.long, device=dev).scatter_(0, torch.where(matched, rank, rows), flat)[:-1]
        live = torch.arange(rows, device=dev) < matched.sum()
        classes = batch.label_classes.reshape(-1)  # (B G)
        is_poly = torch.isin(classes, polygon_class_ids(dev))
        first_row = (pos // q % bsz) * g + m.first.reshape(-1)[pos].clamp(min=0)  # label row of each packed query
        pred_r = render_elements(points.reshape(-1, n, 2)[pos].float(), is_poly[first_row], c.dice_shape, c.tau_line,
                                 c.tau_polygon, active=live)  # fmt: skip
        with torch.no_grad():
            label_r = render_elements(batch.label_points.reshape(-1, n, 2).float(), is_poly, c.dice_shape, c.tau_line,
                                      c.tau_polygon, active=classes >= 0).flatten(1)  # fmt: skip
            pairs = m.assigned.reshape(-1)  # (layers B Q G) as (query, label)
            n_pairs = layers * bsz * g
            slot = torch.where(pairs, torch.cumsum(pairs, 0) - 1, n_pairs)
            index = torch.arange(pairs.shape[0], device=dev)
            pair = torch.full((n_pairs + 1,), -1, dtype=torch.long, device=dev).scatter_(0, slot, index)[:-1]
            ok = pair >= 0
            query, label = pair.clamp(min=0) // g, pair.clamp(min=0) % g
            where = torch.where(ok, rank[query], rows)  # packed row of each pair's query
            src = label_r[(query // q % bsz) * g + label] * ok[:, None]
            target = label_r.new_zeros((rows + 1, label_r.shape[1]))
            target.scatter_reduce_(0, where[:, None].expand_as(src), src, "amax", include_self=True)
            target = target[:-1].view(rows, *c.dice_shape)
        b_of = pos // q % bsz
        if c.dice_masked:
            observed = _resized_mask(batch.bev_mask, c.dice_shape)[b_of]
        else:  # naive training: the label's unobserved cells count as empty
            observed = points.new_ones(c.dice_shape, dtype=torch.float32)
        loss = torch.where(live, masked_dice_loss(pred_r, target, observed), 0.0)
        return loss.new_zeros(layers).index_add(0, pos // (bsz * q), loss)


