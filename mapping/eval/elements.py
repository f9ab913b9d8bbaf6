"""A predicted map element with its score: what the evaluator scores (mapping.eval.chamfer_ap) and
observed-area masking restricts (mapping.eval.observed)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapping.conventions import ELEMENT_CLASS_NAMES


@dataclass(frozen=True)
class ScoredElement:
    """A predicted map element with its confidence."""

    cls: int  # mapping.conventions.MapClass, or CENTERLINE_CLASS
    points: np.ndarray  # (N >= 2, 2) ego-frame metres; polygons closed (first == last)
    score: float

    def __post_init__(self) -> None:
        if not 0 <= int(self.cls) < len(ELEMENT_CLASS_NAMES):
            raise ValueError(f"ScoredElement.cls must be in [0, {len(ELEMENT_CLASS_NAMES)}), got {self.cls}")
        pts = self.points
        if not isinstance(pts, np.ndarray) or pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"ScoredElement.points must be an (N>=2, 2) array, got {getattr(pts, 'shape', pts)}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("ScoredElement.points contains non-finite coordinates")
        if not np.isfinite(self.score):
            raise ValueError(f"ScoredElement.score must be finite, got {self.score}")
