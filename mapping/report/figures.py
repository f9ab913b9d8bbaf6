"""PNG figures of the report: Fig. 5 (BEV coverage, single vs multi-trip) and Fig. 7 (semi-supervised curve).

Fig. 5 as in the paper: the share of keyframes whose coverage m exceeds a threshold tau_m,
over tau_m in [0, 1], one curve per label run (mean coverage in the legend), beside the
histogram of m. Fig. 7: validation mAP (full GT) over the GT fraction, GT-only training vs
fine-tuning the pre-trained model; the pre-trained model without GT as a dashed line.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mapping.data.io import atomic_write_bytes  # noqa: E402


def _save(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=130, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def coverage_figure(curves: Sequence[tuple[str, Sequence[float]]], path: str | Path) -> Path:
    """curves: (label, coverages in [0, 1] of the keyframes) per label run."""
    fig, (ax, hx) = plt.subplots(1, 2, figsize=(9.0, 3.4))
    taus = np.linspace(0.0, 1.0, 201)
    bins = np.linspace(0.0, 1.0, 21)
    for label, values in curves:
        v = np.asarray(values, float)
        if v.size == 0:
            continue
        share = (v[None, :] >= taus[:, None]).mean(axis=1) * 100.0
        line = ax.plot(taus * 100.0, share, label=f"{label} (mean {100 * v.mean():.1f} %, n={v.size})")[0]
        hx.hist(v * 100.0, bins=bins * 100.0, alpha=0.5, color=line.get_color(), label=label)
    ax.set_xlabel(r"coverage threshold $\tau_m$ [%]")
    ax.set_ylabel(r"keyframes with $m \geq \tau_m$ [%]")
    ax.set_xlim(0, 100)
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    hx.set_xlabel("BEV coverage m [%]")
    hx.set_ylabel("keyframes")
    hx.grid(alpha=0.3)
    hx.legend(fontsize=8)
    fig.suptitle("BEV coverage of the pseudo-labels (Fig. 5)")
    return _save(fig, Path(path))


def semisup_figure(
    fractions: Sequence[float],
    gt_only: Sequence[float | None],
    semisup: Sequence[float | None],
    pretrained: float | None,
    path: str | Path,
    gt_equal_steps: Sequence[float | None] | None = None,
    std: tuple[Sequence[float | None], Sequence[float | None], Sequence[float | None] | None] | None = None,
) -> Path:
    """mAP values in [0, 1] per fraction (None: run missing, the point is left out); gt_equal_steps:
    the equal-total-steps GT-only curve, drawn when given; std: per curve (GT only, semi-supervised,
    equal steps) the std over seeds, drawn as error bars."""
    fig, ax = plt.subplots(figsize=(5.0, 3.4))
    x = np.asarray(fractions, float) * 100.0
    stds = std or (None, None, None)
    series = [("GT only", gt_only, "o", stds[0]), ("pre-trained on pseudo-labels + GT", semisup, "s", stds[1])]
    if gt_equal_steps is not None:
        series.append(("GT only, equal total steps", gt_equal_steps, "^", stds[2]))
    for label, ys, marker, sd in series:
        pts = [(xi, 100.0 * y, 100.0 * (sd[k] or 0.0) if sd is not None else 0.0)
               for k, (xi, y) in enumerate(zip(x, ys)) if y is not None]  # fmt: skip
        if pts:
            px, py, pe = zip(*pts)
            if any(pe):
                ax.errorbar(px, py, yerr=pe, marker=marker, label=label, capsize=3)
            else:
                ax.plot(px, py, marker=marker, label=label)
    if pretrained is not None:
        ax.axhline(100.0 * pretrained, color="grey", linestyle="--", linewidth=1, label="pseudo-labels only (0 % GT)")
    values = (*gt_only, *semisup, *(gt_equal_steps or ()), pretrained)
    ax.set_ylim(bottom=0.0, top=max([1.0] + [100.0 * y for y in values if y is not None]) * 1.15)
    ax.set_xscale("log")
    ax.set_xticks(x, [f"{v:g}" for v in x])
    ax.minorticks_off()
    ax.set_xlabel("GT fraction of the training trips [%]")
    ax.set_ylabel("mAP [%]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Semi-supervised training (Fig. 7)")
    return _save(fig, Path(path))
