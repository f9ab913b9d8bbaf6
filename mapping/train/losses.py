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

import numpy as np
import torch
import torch.nn.functional as F

from mapping.conventions import BEV, POLYGON_CLASSES
from mapping.geometry import permutations_torch
from mapping.model.model import MapOutputs
from mapping.train.config import LossConfig
from mapping.train.dataset import Batch
from mapping.train.losses_raster import rendered_dice_loss
from mapping.train.assign.matching import Matching

_EXTENT = (BEV.x_range[1] - BEV.x_range[0], BEV.y_range[1] - BEV.y_range[0])  # metres per unit of (u, v)


@dataclass(frozen=True)
class Losses:
    total: torch.Tensor  # scalar, differentiable
    terms: dict[str, torch.Tensor]  # weighted scalars by name ("d{k}.cls", "cls", "bev_seg", ...), detached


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
    return uv * uv.new_tensor(_EXTENT)  # edge vectors only: the offset cancels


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
    pos = logits.new_tensor(pos_weight)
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
    """All training losses; `reduce_mean` averages N_pos over processes (None: single process)."""

    def __init__(self, cfg: LossConfig, reduce_mean: Callable[[torch.Tensor], torch.Tensor] | None = None):
        self.cfg = cfg
        self.reduce_mean = reduce_mean

    def __call__(self, outputs: MapOutputs, batch: Batch, matchings: Sequence[Sequence[Matching]]) -> Losses:
        if len(matchings) != outputs.num_layers:
            layers, got = outputs.num_layers, len(matchings)
            raise ValueError(f"matchings must have one entry per decoder layer ({layers}), got {got}")
        c = self.cfg
        terms: dict[str, torch.Tensor] = {}
        positives = []
        label_classes = batch.label_classes.cpu().numpy()  # once, not once per layer (a device sync)
        for layer, layer_matchings in enumerate(matchings):
            layer_terms, layer_positives = self._map_losses(outputs, layer, batch, label_classes, layer_matchings)
            positives.append(layer_positives)
            for name, value in layer_terms.items():
                terms[f"d{layer}.{name}"] = value
        if c.dice_weight > 0:
            dice = self._dice(outputs, batch, positives)
            for layer, (_, _, _, num_pos) in enumerate(positives):
                terms[f"d{layer}.dice"] = c.dice_weight * dice[layer] / num_pos
        last = outputs.num_layers - 1
        for name in [k.split(".", 1)[1] for k in terms if k.startswith(f"d{last}.")]:
            terms[name] = terms[f"d{last}.{name}"]
        bev_valid = batch.bev_seg_valid if c.bev_masked else torch.ones_like(batch.bev_seg_valid)
        if c.bev_weight > 0:
            bev = masked_bce(outputs.bev_seg.float(), batch.bev_seg, bev_valid, c.bev_pos_weight)
            terms["bev_seg"] = c.bev_weight * bev
        if c.pv_weight > 0:
            pv = masked_bce(outputs.pv_seg.float(), batch.pv_seg, batch.pv_valid, c.pv_pos_weight)
            terms["pv_seg"] = c.pv_weight * pv
        if c.depth_weight > 0:
            terms["depth"] = c.depth_weight * depth_loss(outputs.depth_logits.float(), batch.depth)
        summed = [v for k, v in terms.items() if k.startswith("d") and "." in k] + [
            terms[k] for k in ("bev_seg", "pv_seg", "depth") if k in terms
        ]
        total = torch.stack(summed).sum()
        return Losses(total, {"loss": total.detach(), **{k: v.detach() for k, v in terms.items()}})

    def _num_pos(self, count: int, like: torch.Tensor) -> torch.Tensor:
        n = like.new_tensor(float(count))
        if self.reduce_mean is not None:
            n = self.reduce_mean(n)
        return n.clamp(min=1.0)

    def _map_losses(
        self, outputs: MapOutputs, layer: int, batch: Batch, label_classes: np.ndarray, matchings: Sequence[Matching]
    ) -> tuple[dict[str, torch.Tensor], tuple]:
        """One layer's focal / point / direction terms, and its positives (sample, query and
        label group of every matched query, N_pos) for the Dice pass over all layers."""
        c = self.cfg
        logits = outputs.cls_logits[layer].float()  # (B, Q, C)
        points = outputs.points[layer].float()  # (B, Q, L, 2)
        bsz, q, _ = logits.shape
        dev = logits.device
        cls_weight = np.ones((bsz, q), np.float32)
        o2o_b, o2o_i, o2o_j, pos_b, pos_i, pos_c = [], [], [], [], [], []
        groups: list[tuple[int, ...]] = []  # labels of each positive, parallel to pos_b / pos_i
        for b, m in enumerate(matchings):
            for i, group in enumerate(m.result.label_groups()):
                if group:
                    pos_b.append(b), pos_i.append(i), pos_c.append(int(label_classes[b, group[0]]))
                    groups.append(group)
            o2o = m.result.o2o
            matched = np.flatnonzero(o2o >= 0)
            o2o_b += [b] * len(matched)
            o2o_i += matched.tolist()
            o2o_j += o2o[matched].tolist()
            if c.cls_exclude_masked:
                cls_weight[b, m.fully_masked & (o2o < 0)] = 0.0
        index = (pos_b, pos_i, pos_c, o2o_b, o2o_i, o2o_j)
        pb, pi, pc, ob, oi, oj = (torch.tensor(v, dtype=torch.long, device=dev) for v in index)
        cls_target = torch.zeros_like(logits)
        cls_target[pb, pi, pc] = 1.0
        num_pos = self._num_pos(len(pos_b), logits)
        out = {}
        focal = sigmoid_focal_loss(logits, cls_target, c.focal_alpha, c.focal_gamma)
        weight = torch.from_numpy(cls_weight).to(dev)[..., None]
        out["cls"] = c.cls_weight * (focal * weight).sum() / num_pos
        pred = points[ob, oi]
        target = batch.label_points[ob, oj].float()
        closed = torch.isin(batch.label_classes[ob, oj], torch.tensor(sorted(POLYGON_CLASSES), device=dev))
        if len(o2o_b):
            l1, perm = best_permutation(pred, target, closed)
        else:
            l1, perm = pred.new_zeros(0), target
        out["pts"] = c.pts_weight * l1.sum() / num_pos
        if c.dir_weight > 0:
            if c.dir_mode == "target":
                d = direction_loss_target(pred, perm) if len(o2o_b) else pred.new_zeros(0)
            else:
                d = direction_loss_self(points[pb, pi])
            out["dir"] = c.dir_weight * d.sum() / num_pos
        # keep the point branch in the graph without any match (DDP expects every output used)
        out["pts"] = out["pts"] + 0.0 * points.sum()
        return out, (pos_b, pos_i, groups, num_pos)

    def _dice(self, outputs: MapOutputs, batch: Batch, positives: Sequence[tuple]) -> torch.Tensor:
        """(layers,) summed masked Dice of every layer's matched queries against the union of
        their labels. All layers and samples go through one pass: one raster launch for the
        matched predictions, one for the labels (rendered once, not once per layer), one
        union and one Dice reduction: a fixed handful of host-device round trips (index
        uploads, the raster's input check) instead of a dozen per (layer, sample).

        Label rows are the padded (B * G) label tensor's: collate pads each sample's labels
        at the end, so label j of batch.labels(b) is row b * G + j (the padding rows are
        rendered too, and never referenced)."""
        c = self.cfg
        num_labels = batch.label_classes.shape[1]
        rows_layer, rows_b, rows_i, groups = [], [], [], []
        for layer, (pos_b, pos_i, layer_groups, _) in enumerate(positives):
            for b, i, group in zip(pos_b, pos_i, layer_groups):
                rows_layer.append(layer), rows_b.append(b), rows_i.append(i)
                groups.append(tuple(b * num_labels + j for j in group))
        points = outputs.points
        per_layer = points.new_zeros(outputs.num_layers, dtype=torch.float32)
        if not groups:
            return per_layer
        dev = points.device
        li, bi, qi = (torch.tensor(v, dtype=torch.long, device=dev) for v in (rows_layer, rows_b, rows_i))
        classes = batch.label_classes.reshape(-1)
        polygon_ids = torch.tensor(sorted(POLYGON_CLASSES), device=classes.device)
        if c.dice_masked:
            observed = _resized_mask(batch.bev_mask, c.dice_shape)[bi]
        else:  # naive training: the label's unobserved cells count as empty
            observed = points.new_ones(c.dice_shape, dtype=torch.float32)
        loss = rendered_dice_loss(
            points[li, bi, qi].float(), batch.label_points.reshape(-1, *batch.label_points.shape[2:]).float(),
            torch.isin(classes, polygon_ids), groups, observed, c.dice_shape, c.tau_line, c.tau_polygon,
        )  # fmt: skip
        return per_layer.index_add(0, li, loss)
