"""What the solvers take: one assignment problem on the host, or a padded batch of them on a device."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mapping.conventions import ELEMENT_CLASS_NAMES


@dataclass(frozen=True)
class AssignmentProblem:
    """Host-side costs of one sample and decoder layer; the input of mapping.train.assign.hybrid."""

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


@dataclass(frozen=True)
class ProblemBatch:
    """The costs of P problems as padded tensors on one device: the batched solver's input.

    Labels are compacted at the front of G columns (label_classes -1 past them). Subsegments
    sit in K slots per prediction, filled for the predictions that can take a one-to-many
    match (2 <= sub_count <= K, K = the largest subset size); the others keep only their
    count (0: fully masked). Costs are float64 c_o2o as in AssignmentProblem.
    """

    o2o_cost: torch.Tensor  # (P, Q, G) float64; 0 past the problem's labels
    label_classes: torch.Tensor  # (P, G) int64 map class, -1 = padding
    sub_count: torch.Tensor  # (P, Q) int64 observed subsegments of each prediction
    sub_cost: torch.Tensor  # (P, Q, K, G) float64 c_o2o of slot s of prediction i; 0 where not filled
    sub_distance: torch.Tensor  # (P, Q, K, G) float64 metres (overlap distance); inf where not filled
    num_classes: int = len(ELEMENT_CLASS_NAMES)  # label classes lie in 0..num_classes - 1

    def __post_init__(self) -> None:
        p, q, g = self.o2o_cost.shape
        k = self.sub_cost.shape[2] if self.sub_cost.ndim == 4 else -1
        shapes = {"label_classes": (p, g), "sub_count": (p, q), "sub_cost": (p, q, k, g), "sub_distance": (p, q, k, g)}
        for name, shape in shapes.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"ProblemBatch.{name} must be {shape}, got {tuple(getattr(self, name).shape)}")

    @property
    def num_problems(self) -> int:
        return int(self.o2o_cost.shape[0])

    @property
    def slots(self) -> int:
        return int(self.sub_cost.shape[2])

    def filled(self) -> torch.Tensor:
        """(P, Q, K) bool: slot s of prediction i holds a subsegment."""
        count = self.sub_count[..., None]
        s = torch.arange(self.slots, device=count.device)
        return (s < count) & (count >= 2) & (count <= self.slots)

    @staticmethod
    def from_problems(problems: Sequence[AssignmentProblem], slots: int, device: torch.device | str = "cpu"):
        """Host problems -> a batch (Q must agree; subsegments of predictions with 2..slots of them fill slots)."""
        if not problems:
            raise ValueError("ProblemBatch.from_problems needs at least one problem")
        q = problems[0].num_predictions
        if any(pr.num_predictions != q for pr in problems):
            raise ValueError(f"every problem needs the same number of predictions ({q})")
        p, g = len(problems), max(pr.num_labels for pr in problems)
        o2o, classes = np.zeros((p, q, g)), np.full((p, g), -1, np.int64)
        count = np.zeros((p, q), np.int64)
        sub, dist = np.zeros((p, q, slots, g)), np.full((p, q, slots, g), np.inf)
        for k, pr in enumerate(problems):
            n = pr.num_labels
            o2o[k, :, :n], classes[k, :n] = pr.o2o_cost, pr.label_classes
            count[k] = pr.subsegment_counts()
            starts = np.cumsum(count[k]) - count[k]
            for i in np.flatnonzero((count[k] >= 2) & (count[k] <= slots)):
                rows = starts[i] + np.arange(count[k, i])
                sub[k, i, : len(rows), :n], dist[k, i, : len(rows), :n] = pr.sub_cost[rows], pr.sub_distance[rows]
        t = lambda a: torch.from_numpy(a).to(device)  # noqa: E731
        return ProblemBatch(t(o2o), t(classes), t(count), t(sub), t(dist), max(int(classes.max(initial=0)) + 1, 1))

    def to_problems(self, index: Sequence[int] | None = None) -> list[AssignmentProblem]:
        """Host AssignmentProblems of the problems `index` (default all), in one copy per field.

        Subsegments outside the slots (of predictions with one, or more than K) come back as rows
        of cost 0 at distance inf: the program never uses them (such a prediction takes no
        one-to-many match), only their count.
        """
        sel = list(range(self.num_problems)) if index is None else [int(k) for k in index]
        if not sel:
            return []
        at = torch.tensor(sel, device=self.o2o_cost.device)
        o2o, classes, count, sub, dist = (t[at].cpu().numpy() for t in
                                          (self.o2o_cost, self.label_classes, self.sub_count, self.sub_cost,
                                           self.sub_distance))  # fmt: skip
        out = []
        for k in range(len(sel)):
            n = int((classes[k] >= 0).sum())
            owner = np.repeat(np.arange(count.shape[1]), count[k]).astype(np.int64)
            rows_cost, rows_dist = np.zeros((len(owner), n)), np.full((len(owner), n), np.inf)
            starts = np.cumsum(count[k]) - count[k]
            for i in np.flatnonzero((count[k] >= 2) & (count[k] <= self.slots)):
                rows = starts[i] + np.arange(count[k, i])
                rows_cost[rows], rows_dist[rows] = sub[k, i, : count[k, i], :n], dist[k, i, : count[k, i], :n]
            out.append(AssignmentProblem(o2o[k, :, :n], classes[k, :n], owner, rows_cost, rows_dist))
        return out
