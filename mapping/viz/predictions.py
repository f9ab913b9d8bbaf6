"""Qualitative BEV figures of a model's predictions (and pseudo-labels) against the GT map.

As the paper's qualitative figures: lane dividers orange, pedestrian crossings blue, road
boundaries red, in the ego frame (x up, y left; mapping.conventions). One row per sample,
panels left to right: the GT, the pseudo-label (when there is one) and the prediction, each
over the sample's observed mask (observed light, unobserved grey), with the GT drawn grey
under the pseudo-label and the prediction for comparison. Predictions are drawn from a
score threshold (MapTR's visualisation: 0.4); the panel title says how many passed it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mapping.conventions import BEV, BevGrid  # noqa: E402
from mapping.data.records import MapElement, VectorMap  # noqa: E402
from mapping.eval.chamfer_ap import ScoredElement  # noqa: E402
from mapping.geometry import BevMask  # noqa: E402
from mapping.viz.plots import plot_bev  # noqa: E402

DEFAULT_MIN_SCORE = 0.4
OBSERVED_RGB, UNOBSERVED_RGB = (246, 246, 246), (196, 196, 196)
GT_UNDERLAY = "0.55"  # grey of the GT drawn under labels and predictions


@dataclass(frozen=True)
class QualitativeSample:
    """What one row of the figure shows."""

    token: str
    gt: VectorMap  # ego frame, metres
    prediction: tuple[ScoredElement, ...] | None = None  # None: no prediction panel
    label: VectorMap | None = None  # a pseudo-label; None: no pseudo-label panel
    mask: BevMask | None = None  # observed area (the pseudo-label's); None: no mask drawn


def confident(prediction: Sequence[ScoredElement], min_score: float) -> VectorMap:
    """The predicted elements with score >= min_score, highest first."""
    kept = sorted((p for p in prediction if p.score >= min_score), key=lambda p: -p.score)
    return VectorMap(tuple(MapElement(p.cls, p.points) for p in kept))


def mask_background(mask: BevMask | None, grid: BevGrid = BEV) -> np.ndarray:
    """(H, W, 3) uint8 over mask.grid (or grid): observed light, unobserved grey; all light without a mask."""
    if mask is None:
        return np.full((*grid.shape, 3), OBSERVED_RGB, dtype=np.uint8)
    out = np.empty((*mask.mask.shape, 3), dtype=np.uint8)
    out[mask.mask], out[~mask.mask] = OBSERVED_RGB, UNOBSERVED_RGB
    return out


def _panel(ax, vmap: VectorMap, bg: np.ndarray, grid: BevGrid, title: str, gt: VectorMap | None, legend: bool) -> None:
    if gt is not None:
        plot_bev(ax, gt, bg, grid, colour=GT_UNDERLAY, lw=2.5, legend=False)
        bg = None  # drawn once
    plot_bev(ax, vmap, bg, grid, title, legend=legend)


def qualitative_figure(samples: Sequence[QualitativeSample], min_score: float = DEFAULT_MIN_SCORE, title: str = ""):
    """A matplotlib Figure, one row per sample (save with mapping.viz.plots.save_figure, or log it)."""
    if not samples:
        raise ValueError("qualitative_figure: need at least one sample")
    columns = ["gt"] + ["label"] * any(s.label is not None for s in samples)
    columns += ["prediction"] * any(s.prediction is not None for s in samples)
    fig, axes = plt.subplots(len(samples), len(columns), figsize=(2.7 * len(columns), 4.9 * len(samples)),
                             squeeze=False)  # fmt: skip
    for r, s in enumerate(samples):
        grid = s.mask.grid if s.mask is not None else BEV
        bg = mask_background(s.mask, grid)
        for c, column in enumerate(columns):
            ax = axes[r, c]
            if column == "gt":
                cov = f", observed {100 * s.mask.coverage:.0f} %" if s.mask is not None else ""
                _panel(ax, s.gt, bg, grid, f"{s.token}\nGT{cov}", None, legend=r == 0)
            elif column == "label" and s.label is not None:
                _panel(ax, s.label, bg, grid, f"pseudo-label ({len(s.label.elements)}) over GT", s.gt, False)
            elif column == "prediction" and s.prediction is not None:
                shown = confident(s.prediction, min_score)
                best = max((p.score for p in s.prediction), default=float("nan"))
                _panel(ax, shown, bg, grid, f"prediction: {len(shown.elements)} of {len(s.prediction)} with score "
                                            f">= {min_score:g}\n(best {best:.2f}) over GT", s.gt, False)  # fmt: skip
            else:
                ax.set_axis_off()
                ax.set_title(f"no {column.replace('label', 'pseudo-label')}", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def pick_tokens(tokens: Sequence[str], count: int) -> list[str]:
    """`count` tokens spread evenly over the sorted tokens (the same ones at every evaluation of a run)."""
    ordered = sorted(tokens)
    if count <= 0 or not ordered:
        return []
    if count >= len(ordered):
        return ordered
    return [ordered[int(i)] for i in np.linspace(0, len(ordered) - 1, count).round()]
