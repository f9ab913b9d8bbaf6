"""How much map a model draws: per class, the length of its predictions against the GT's and the labels'.

A diagnostic beside Chamfer AP for the boundary collapse of mask-aware training (issue 20): a class
whose predictions shrink to stubs (or vanish) scores no AP however well placed they are. Per class,
averaged over the samples: the summed length (metres, ego frame) and count of the predictions scoring
at least `score_threshold`, of the GT elements over the full range, of the GT inside the observed mask
(mapping.eval.observed, as observed-area AP clips it) and of the pseudo-labels where given. A polygon
counts its ring.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Optional

import numpy as np

from mapping.conventions import MAP_CLASS_NAMES
from mapping.data.records import VectorMap
from mapping.eval.chamfer_ap import ScoredElement
from mapping.eval.observed import mask_elements
from mapping.geometry import BevMask

DEFAULT_SCORE_THRESHOLD = 0.3  # MapTR's visualisation threshold


def polyline_length(points: np.ndarray) -> float:
    p = np.asarray(points, dtype=np.float64)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


@dataclass(frozen=True)
class ClassLengths:
    """One class, means per sample: summed element length in metres and element count."""

    name: str
    predicted_m: float
    predicted_count: float
    gt_m: float
    gt_count: float
    gt_observed_m: Optional[float] = None  # GT clipped to the observed mask (None: no masks)
    label_m: Optional[float] = None  # pseudo-labels (None: no labels given)
    label_count: Optional[float] = None

    @property
    def predicted_per_gt(self) -> float:
        """Predicted length over GT length (1: as much drawn as exists; ~0: collapsed)."""
        return self.predicted_m / self.gt_m if self.gt_m > 0 else float("nan")


@dataclass(frozen=True)
class LengthStats:
    """Per-class length diagnostics of one evaluation (mapping.train.trainer records it with the AP)."""

    score_threshold: float
    num_samples: int
    classes: tuple[ClassLengths, ...]

    def of(self, name: str) -> ClassLengths:
        for c in self.classes:
            if c.name == name:
                return c
        raise KeyError(f"no class {name!r} in the length stats; classes: {[c.name for c in self.classes]}")

    def to_json(self) -> dict:
        return {"score_threshold": self.score_threshold, "num_samples": self.num_samples,
                "classes": {c.name: {k: getattr(c, k) for k in ("predicted_m", "predicted_count", "gt_m", "gt_count",
                                                                "gt_observed_m", "label_m", "label_count")}
                            for c in self.classes}}  # fmt: skip

    @staticmethod
    def from_json(d: Mapping, where: str = "lengths") -> "LengthStats":
        try:
            classes = tuple(ClassLengths(name, **{k: (None if v is None else float(v)) for k, v in c.items()})
                            for name, c in d["classes"].items())  # fmt: skip
            return LengthStats(float(d["score_threshold"]), int(d["num_samples"]), classes)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise ValueError(f"{where}: not a length summary (missing or malformed field {e!r})") from e


def length_stats(
    predictions: Mapping[str, tuple[ScoredElement, ...]],
    ground_truth: Mapping[str, VectorMap],
    masks: Mapping[str, BevMask] | None = None,
    labels: Mapping[str, VectorMap] | None = None,
    score_threshold: float = DEFAULT_SCORE_THRESHOLD,
    class_names: tuple[str, ...] = MAP_CLASS_NAMES,
) -> LengthStats:
    """Means over the GT's samples (predictions missing for a sample count as none)."""
    tokens = sorted(ground_truth)
    n = max(len(tokens), 1)
    c = len(class_names)
    pred_m, pred_n, gt_m, gt_n = np.zeros(c), np.zeros(c), np.zeros(c), np.zeros(c)
    obs_m, lab_m, lab_n = np.zeros(c), np.zeros(c), np.zeros(c)
    for t in tokens:
        for e in predictions.get(t, ()):
            if e.score >= score_threshold and int(e.cls) < c:
                pred_m[int(e.cls)] += polyline_length(e.points)
                pred_n[int(e.cls)] += 1
        gt = [e for e in ground_truth[t].elements if int(e.cls) < c]
        for e in gt:
            gt_m[int(e.cls)] += polyline_length(e.points)
            gt_n[int(e.cls)] += 1
        if masks is not None and t in masks:
            for e in mask_elements(gt, masks[t]):
                obs_m[int(e.cls)] += polyline_length(e.points)
        if labels is not None and t in labels:
            for e in labels[t].elements:
                if int(e.cls) < c:
                    lab_m[int(e.cls)] += polyline_length(e.points)
                    lab_n[int(e.cls)] += 1
    has_masks = masks is not None and any(t in masks for t in tokens)
    has_labels = labels is not None and any(t in labels for t in tokens)
    classes = tuple(
        ClassLengths(name, pred_m[k] / n, pred_n[k] / n, gt_m[k] / n, gt_n[k] / n,
                     obs_m[k] / n if has_masks else None, lab_m[k] / n if has_labels else None,
                     lab_n[k] / n if has_labels else None)  # fmt: skip
        for k, name in enumerate(class_names)
    )
    return LengthStats(float(score_threshold), len(tokens), classes)
