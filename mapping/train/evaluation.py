"""Model outputs -> scored map elements -> Chamfer AP on a validation split (mapping.eval).

Decoding follows MapTR's NMS-free coder: the last decoder layer's sigmoid scores over
all Q x C (query, class) pairs, the top `max_predictions` of them become elements of
that class with the query's points, denormalised to ego metres (x forward, y left).
Predictions are paired with the GT by sample token.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from mapping.conventions import denormalize_points
from mapping.data.records import VectorMap
from mapping.eval.chamfer_ap import ChamferApResult, ScoredElement, evaluate_chamfer_ap
from mapping.geometry import BevMask
from mapping.model.model import MapOutputs
from mapping.train.progress import progress_bar


def decode(outputs: MapOutputs, max_predictions: int) -> list[tuple[ScoredElement, ...]]:
    """Per sample, the top-scoring (query, class) pairs of the last decoder layer as elements."""
    scores = outputs.cls_logits[-1].float().sigmoid()  # (B, Q, C)
    points = outputs.points[-1].float()  # (B, Q, L, 2)
    b, q, c = scores.shape
    k = min(max_predictions, q * c)
    top, index = scores.flatten(1).topk(k, dim=1)
    query, cls = index // c, index % c
    pts = torch.gather(points, 1, query[..., None, None].expand(-1, -1, *points.shape[2:]))
    top, cls, pts = top.cpu().numpy(), cls.cpu().numpy(), denormalize_points(pts.cpu().double().numpy())
    return [tuple(ScoredElement(int(cls[i, n]), pts[i, n], float(top[i, n])) for n in range(k)) for i in range(b)]


@torch.no_grad()
def predict(
    model: nn.Module, loader: DataLoader, device: torch.device, max_predictions: int, amp: bool = False,
    progress: bool = False,
) -> dict[str, tuple[ScoredElement, ...]]:  # fmt: skip
    """{token: predicted elements} over a loader of Batches, the model in eval mode (a progress bar
    with ETA when progress and stderr is interactive: mapping.train.progress)."""
    was_training = model.training
    model.eval()
    out: dict[str, tuple[ScoredElement, ...]] = {}
    try:
        for batch in progress_bar(progress, iterable=loader, desc="eval", unit="batch", leave=False):
            batch = batch.to(device, non_blocking=True)
            with torch.autocast(device_type=device.type, dtype=torch.float16, enabled=amp):
                outputs = model(batch.images, batch.intrinsics, batch.cam_to_ego, batch.img_aug)
            out.update(zip(batch.tokens, decode(outputs, max_predictions)))
    finally:
        model.train(was_training)
    return out


def evaluate(
    predictions: Mapping[str, tuple[ScoredElement, ...]],
    ground_truth: Mapping[str, VectorMap],
    masks: Mapping[str, BevMask] | None = None,
) -> list[ChamferApResult]:
    """Full-range AP, and observed-area AP when masks (one per GT token) are given."""
    results = [evaluate_chamfer_ap(predictions, ground_truth)]
    if masks:
        results.append(evaluate_chamfer_ap(predictions, ground_truth, masks=masks))
    return results


def mean_ap_summary(results: list[ChamferApResult]) -> dict[str, float]:
    return {f"mAP/{r.mode}": float(r.mean_ap) for r in results} | {
        f"AP/{r.mode}/{name}": float(ap) for r in results for name, ap in zip(r.class_names, np.asarray(r.class_ap))
    }
