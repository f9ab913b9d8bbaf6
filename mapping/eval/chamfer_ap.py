"""MapTR's Chamfer-distance average precision for vectorised HD-map elements.

Protocol (hustvl/MapTR, projects/mmdet3d_plugin/datasets/map_utils/mean_ap.py and
tpfp.py), reproduced step by step:
- Every GT element is resampled to 100 points by arc length (a polygon is its closed
  ring, first == last, taken as a line); so is every prediction, except one of exactly
  100 points, which MapTR's get_cls_results uses as it is (keep_exact_count=True, the
  default; False resamples it too: on unevenly spaced points the two differ).
  Coordinates: ego frame, metres.
- Per sample and class, the Chamfer distance of a pair is the mean of the two directed
  mean nearest-point distances. As in MapTR, only pairs whose 2 m flat-capped, mitred
  line buffers intersect get a distance; the others never match. (MapTR finds them with
  an STRtree; here only pairs within the largest threshold are tested, which decides
  every match the same way and skips most distance and buffer computations.)
- Greedy matching by descending score: a prediction takes its single nearest GT; it is
  a true positive if that distance is <= the threshold and the GT is not yet taken,
  otherwise a false positive (even if another free GT is within the threshold).
- Per class over all samples, predictions sorted by score give cumulative precision
  and recall; AP is the area under the monotone precision envelope (VOC 'area' mode).
- AP is computed at 0.5 / 1.0 / 1.5 m, averaged over thresholds, then over classes.
  A class without GT has AP 0 and still counts in the mean (MapTR's cls_aps.mean()).

Departures, both invisible when scores are distinct:
- Samples are paired by token, never by list order.
- Equal scores: MapTR's unstable argsort makes its curve depend on input order (all
  pseudo-labels score 1). Here precision and recall are taken only after the last
  prediction of each group of equal scores, which is order independent; with distinct
  scores this is MapTR's curve exactly. Direction: this is MapTR's curve with the false
  positives of every tie group ranked before its true positives, the LOWEST AP that any
  order of the tied predictions gives (a pessimistic bound, by design: a score that
  cannot rank its predictions earns no credit for an order); MapTR's own result lies
  between this and the highest, depending on the input order
  (tests/test_chamfer_ap.py checks the bound against every order).

Observed-area mode (paper Sec. 4.2, reference `mask_gt`): each GT element is resampled
to 20 points, split by the sample's label mask into runs of >= 4 points and resampled
(mapping.eval.observed); predictions are left as they are unless asked to be masked.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from scipy.spatial.distance import cdist

from mapping.conventions import (
    CENTERLINE_CLASS, ELEMENT_CLASS_NAMES, EVAL_RESAMPLE_POINTS, EVAL_THRESHOLDS_M, MAP_CLASS_NAMES,
)  # fmt: skip
from mapping.data.records import MapElement, VectorMap
from mapping.eval.elements import ScoredElement
from mapping.eval.observed import mask_elements, mask_scored_elements
from mapping.geometry import BevMask, resample_polyline

MAPTR_BUFFER_M = 2.0  # MapTR's custom_polyline_score(linewidth=2.): the candidate-pair filter


@dataclass(frozen=True)
class ChamferApResult:
    """AP per threshold and class, with the counts behind it."""

    mode: str  # "full" or "observed"
    class_names: tuple[str, ...]
    thresholds: tuple[float, ...]  # metres
    ap: np.ndarray  # (T, C) in [0, 1]
    num_gt: tuple[int, ...]  # (C,) GT elements (after masking in observed mode)
    num_pred: tuple[int, ...]  # (C,) predictions
    num_samples: int
    num_points: int = EVAL_RESAMPLE_POINTS  # arc-length resampling of every element
    buffer_filter: bool = True  # MapTR's 2 m buffer-overlap condition on pairs
    mask_predictions: bool = False  # observed mode: predictions split by the mask too
    reclose_cut_polygons: bool = True  # observed mode: cut GT polygons closed again
    keep_exact_count: bool = True  # a prediction of exactly num_points points is not resampled (MapTR)

    @property
    def class_ap(self) -> np.ndarray:
        """(C,) AP averaged over thresholds."""
        return self.ap.mean(axis=0)

    @property
    def mean_ap(self) -> float:
        return float(self.class_ap.mean()) if self.ap.size else 0.0

    def to_dict(self) -> dict:
        """JSON-able summary: per class AP per threshold and mean, mAP, counts."""
        thr_keys = [f"{t:.1f}" for t in self.thresholds]
        per_class = {}
        for c, name in enumerate(self.class_names):
            per_class[name] = {k: float(self.ap[i, c]) for i, k in enumerate(thr_keys)}
            per_class[name]["mean"] = float(self.class_ap[c])
        return {
            "mode": self.mode,
            "mAP": self.mean_ap,
            "mAP_per_threshold": {k: float(self.ap[i].mean()) for i, k in enumerate(thr_keys)},
            "AP": per_class,
            "num_gt": dict(zip(self.class_names, self.num_gt)),
            "num_pred": dict(zip(self.class_names, self.num_pred)),
            "classes_without_gt": [n for n, g in zip(self.class_names, self.num_gt) if g == 0],
            "num_samples": self.num_samples,
            "thresholds_m": list(self.thresholds),
            "protocol": {
                "num_points": self.num_points,
                "keep_exact_count": self.keep_exact_count,
                "buffer_filter": self.buffer_filter,
                "ties": "grouped",  # the lowest AP of any order of tied scores (module docstring)
                "threshold_inclusive": True,
                **(
                    {"mask_predictions": self.mask_predictions, "reclose_cut_polygons": self.reclose_cut_polygons}
                    if self.mode == "observed"
                    else {}
                ),
            },
        }

    @staticmethod
    def from_dict(d: Mapping, where: str = "ChamferApResult") -> "ChamferApResult":
        """Inverse of to_dict (a run report's evaluation read back); ValueError naming `where` and the field."""
        try:
            names = tuple(d["AP"])
            thresholds = tuple(float(t) for t in d["thresholds_m"])
            keys = [f"{t:.1f}" for t in thresholds]
            ap = np.array([[float(d["AP"][n][k]) for n in names] for k in keys], dtype=np.float64).reshape(len(keys),
                                                                                                        len(names))
            proto = d.get("protocol", {})
            return ChamferApResult(
                str(d["mode"]), names, thresholds, ap, tuple(int(d["num_gt"][n]) for n in names),
                tuple(int(d["num_pred"][n]) for n in names), int(d["num_samples"]),
                int(proto.get("num_points", EVAL_RESAMPLE_POINTS)), bool(proto.get("buffer_filter", True)),
                bool(proto.get("mask_predictions", False)), bool(proto.get("reclose_cut_polygons", True)),
            )  # fmt: skip
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise ValueError(f"{where}: not a Chamfer AP result (missing or malformed field {e!r})") from e


# ----------------------------------------------------------------------------- building blocks


def _pair_chamfer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, S, 2), (K, S', 2) -> (K,) Chamfer distance of each pair (scipy's cdist: fastest here)."""
    out = np.empty(len(a))
    for k in range(len(a)):
        d = cdist(a[k], b[k])
        out[k] = 0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean())
    return out


def chamfer_distance_matrix(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(P, S, 2), (G, S', 2) -> (P, G): mean of the two directed mean nearest-point distances."""
    pi, gi = np.meshgrid(np.arange(len(pred)), np.arange(len(gt)), indexing="ij")
    return _pair_chamfer(pred[pi.ravel()], gt[gi.ravel()]).reshape(len(pred), len(gt))


def _bbox_gap(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(P, G) distance between bounding boxes: a lower bound of every point distance, so of the Chamfer distance."""
    plo, phi = pred.min(axis=1), pred.max(axis=1)
    glo, ghi = gt.min(axis=1), gt.max(axis=1)
    gap = np.maximum(glo[None] - phi[:, None], 0.0) + np.maximum(plo[:, None] - ghi[None], 0.0)  # (P, G, 2)
    return np.sqrt((gap**2).sum(-1))


def sample_distances(
    pred: np.ndarray, gt: np.ndarray, max_distance: float = np.inf, buffer_filter: bool = True
) -> np.ndarray:
    """(P, G) Chamfer distances of one sample and class.

    inf where MapTR's buffer filter drops the pair, and (for speed) wherever the distance
    exceeds max_distance: with max_distance = the largest threshold the matching is
    unchanged, since such a pair can neither be a match nor beat a closer GT.
    """
    dist = np.full((len(pred), len(gt)), np.inf)
    if len(pred) == 0 or len(gt) == 0:
        return dist
    pi, gi = np.nonzero(_bbox_gap(pred, gt) <= max_distance)
    d = _pair_chamfer(pred[pi], gt[gi])
    near = d <= max_distance
    pi, gi, d = pi[near], gi[near], d[near]
    if buffer_filter and len(d):
        # MapTR's candidate filter: the pair's 2 m flat-capped, mitred line buffers must intersect;
        # a zero-length element has an empty buffer and never pairs. Each element is buffered once.
        up, inv_p = np.unique(pi, return_inverse=True)
        ug, inv_g = np.unique(gi, return_inverse=True)
        kw = dict(cap_style="flat", join_style="mitre")
        pbuf = shapely.buffer(shapely.linestrings(pred[up]), MAPTR_BUFFER_M, **kw)
        gbuf = shapely.buffer(shapely.linestrings(gt[ug]), MAPTR_BUFFER_M, **kw)
        ok = shapely.intersects(pbuf[inv_p], gbuf[inv_g])
        pi, gi, d = pi[ok], gi[ok], d[ok]
    dist[pi, gi] = d
    return dist


def greedy_match(dist: np.ndarray, scores: np.ndarray, threshold: float) -> np.ndarray:
    """(P,) bool true positives of one sample (MapTR's custom_tpfp_gen).

    Predictions are visited by descending score (equal scores: nearer first; the number
    of true positives within a group of equal scores does not depend on that order).
    """
    num_pred, num_gt = dist.shape
    tp = np.zeros(num_pred, dtype=bool)
    if num_pred == 0 or num_gt == 0:
        return tp
    nearest = dist.argmin(axis=1)
    best = dist[np.arange(num_pred), nearest]
    taken = np.zeros(num_gt, dtype=bool)
    for i in np.lexsort((best, -scores)):
        if best[i] <= threshold and not taken[nearest[i]]:
            taken[nearest[i]] = True
            tp[i] = True
    return tp


def average_precision(recalls: np.ndarray, precisions: np.ndarray) -> float:
    """Area under the monotone precision envelope (MapTR / mmdet average_precision, mode='area')."""
    mrec = np.concatenate([[0.0], recalls, [1.0]])
    mpre = np.concatenate([[0.0], precisions, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    ind = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[ind + 1] - mrec[ind]) * mpre[ind + 1]))


def class_average_precision(scores: np.ndarray, tp: np.ndarray, num_gt: int) -> float:
    """AP of one class from every prediction's score and TP flag over all samples."""
    order = np.argsort(-scores, kind="stable")
    s, hit = scores[order], tp[order].astype(np.float64)
    ctp, cfp = np.cumsum(hit), np.cumsum(1.0 - hit)
    # evaluate only after the last prediction of each group of equal scores
    last = np.flatnonzero(np.append(s[1:] != s[:-1], True)) if len(s) else np.zeros(0, dtype=int)
    eps = np.finfo(np.float32).eps  # as MapTR
    recalls = ctp[last] / max(num_gt, eps)
    precisions = ctp[last] / np.maximum(ctp[last] + cfp[last], eps)
    return average_precision(recalls, precisions)


# ----------------------------------------------------------------------------- evaluation


def _resampled(points_list: Sequence[np.ndarray], num_points: int, keep_exact_count: bool = False) -> np.ndarray:
    """(K, num_points, 2) arc-length resampled elements; keep_exact_count: an element of exactly
    num_points points as it is (MapTR's treatment of predictions)."""
    if not points_list:
        return np.zeros((0, num_points, 2))
    keep = lambda p: keep_exact_count and len(p) == num_points  # noqa: E731
    return np.stack([np.asarray(p, np.float64) if keep(p) else resample_polyline(p, num_points) for p in points_list])


def _default_class_names(ground_truth: Mapping, predictions: Mapping) -> tuple[str, ...]:
    """The map classes; with the centerline class when any element carries it."""
    for elements in (*ground_truth.values(), *predictions.values()):
        elements = elements.elements if isinstance(elements, VectorMap) else elements
        if any(int(e.cls) == CENTERLINE_CLASS for e in elements):
            return ELEMENT_CLASS_NAMES
    return MAP_CLASS_NAMES


def _check_tokens(predictions: Mapping, ground_truth: Mapping, missing: str) -> None:
    extra = sorted(set(predictions) - set(ground_truth))
    if extra:
        raise ValueError(f"predictions for {len(extra)} tokens without ground truth, e.g. {extra[:3]}")
    absent = sorted(set(ground_truth) - set(predictions))
    if absent and missing == "error":
        raise ValueError(
            f"no predictions for {len(absent)} ground-truth tokens, e.g. {absent[:3]} "
            "(pass missing='empty' to score them as samples without predictions)"
        )
    if missing not in ("error", "empty"):
        raise ValueError(f"missing must be 'error' or 'empty', got {missing!r}")


def evaluate_chamfer_ap(
    predictions: Mapping[str, Sequence[ScoredElement]],
    ground_truth: Mapping[str, VectorMap | Sequence[MapElement]],
    *,
    masks: Mapping[str, BevMask] | None = None,
    mask_predictions: bool = False,
    reclose_cut_polygons: bool = True,
    thresholds: Sequence[float] = EVAL_THRESHOLDS_M,
    num_points: int = EVAL_RESAMPLE_POINTS,
    class_names: Sequence[str] | None = None,
    buffer_filter: bool = True,
    missing: str = "error",
    class_ids: Sequence[int] | None = None,
    keep_exact_count: bool = True,
) -> ChamferApResult:
    """Chamfer AP of predictions against GT, both keyed by sample token.

    masks=None scores the full range; with masks (one per GT token) the GT is restricted
    to the observed area (mapping.eval.observed), and so are the predictions if
    mask_predictions. missing='empty' scores GT tokens without predictions as empty
    samples instead of raising. class_names=None: the three map classes, plus
    "centerline" when any GT or prediction has CENTERLINE_CLASS; class_ids are the
    element classes scored under those names (default 0 .. len(class_names) - 1).
    keep_exact_count: a prediction of exactly num_points points is used as it is, as MapTR
    does; False resamples every prediction (GT is always resampled).
    """
    _check_tokens(predictions, ground_truth, missing)
    tokens = sorted(ground_truth)
    if masks is not None:
        lacking = [t for t in tokens if t not in masks]
        if lacking:
            raise ValueError(f"observed-area evaluation needs a mask for every token; missing for {lacking[:3]}")
    if class_names is None:
        class_names = _default_class_names(ground_truth, predictions)
    class_ids = tuple(range(len(class_names))) if class_ids is None else tuple(int(c) for c in class_ids)
    if len(class_ids) != len(class_names):
        raise ValueError(f"class_ids must name one class per class_names entry ({len(class_names)}), got {class_ids}")
    num_classes = len(class_names)
    per_class_scores: list[list[np.ndarray]] = [[] for _ in range(num_classes)]
    per_class_tp: list[list[np.ndarray]] = [[] for _ in range(num_classes)]
    num_gt = np.zeros(num_classes, dtype=int)
    for token in tokens:
        gts = ground_truth[token]
        gts = tuple(gts.elements) if isinstance(gts, VectorMap) else tuple(gts)
        preds = tuple(predictions.get(token, ()))
        if masks is not None:
            gts = mask_elements(gts, masks[token], reclose_cut_polygons=reclose_cut_polygons)
            if mask_predictions:
                preds = mask_scored_elements(preds, masks[token], reclose_cut_polygons=reclose_cut_polygons)
        for c, cid in enumerate(class_ids):
            gt_pts = _resampled([g.points for g in gts if int(g.cls) == cid], num_points)
            cls_preds = [p for p in preds if int(p.cls) == cid]
            pred_pts = _resampled([p.points for p in cls_preds], num_points, keep_exact_count)
            scores = np.array([float(p.score) for p in cls_preds], dtype=np.float64)
            num_gt[c] += len(gt_pts)
            dist = sample_distances(pred_pts, gt_pts, max(thresholds), buffer_filter)
            per_class_scores[c].append(scores)
            tp = [greedy_match(dist, scores, t) for t in thresholds]
            per_class_tp[c].append(np.stack(tp).reshape(len(thresholds), -1))
    ap = np.zeros((len(thresholds), num_classes))
    num_pred = []
    for c in range(num_classes):
        scores = np.concatenate(per_class_scores[c]) if per_class_scores[c] else np.zeros(0)
        tps = np.concatenate(per_class_tp[c], axis=1) if per_class_tp[c] else np.zeros((len(thresholds), 0), bool)
        num_pred.append(int(len(scores)))
        for i in range(len(thresholds)):
            ap[i, c] = class_average_precision(scores, tps[i], int(num_gt[c]))
    return ChamferApResult(
        mode="full" if masks is None else "observed",
        class_names=tuple(class_names),
        thresholds=tuple(float(t) for t in thresholds),
        ap=ap,
        num_gt=tuple(int(n) for n in num_gt),
        num_pred=tuple(num_pred),
        num_samples=len(tokens),
        num_points=num_points,
        buffer_filter=buffer_filter,
        mask_predictions=mask_predictions,
        reclose_cut_polygons=reclose_cut_polygons,
        keep_exact_count=keep_exact_count,
    )


def markdown_table(results: ChamferApResult | Sequence[ChamferApResult], per_threshold: bool = False) -> str:
    """Rows per result (mode), columns per class and mAP, AP in percent as the paper reports it."""
    results = [results] if isinstance(results, ChamferApResult) else list(results)
    if not results:
        return ""
    names = results[0].class_names
    header = ["mode"] + list(names) + ["mAP"]
    if per_threshold:
        header += [f"mAP@{t:.1f}m" for t in results[0].thresholds]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    for r in results:
        if r.class_names != names:
            raise ValueError(f"results have different classes: {names} vs {r.class_names}")
        cells = [r.mode] + [f"{100 * v:.1f}" for v in r.class_ap] + [f"{100 * r.mean_ap:.1f}"]
        if per_threshold:
            cells += [f"{100 * v:.1f}" for v in r.ap.mean(axis=1)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
