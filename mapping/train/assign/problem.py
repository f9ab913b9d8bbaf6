"""The host-side record of one assignment problem (one sample and decoder layer)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
