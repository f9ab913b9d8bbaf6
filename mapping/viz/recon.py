"""Figures of BEV reconstructions: colour, classes, truth and height error of one keyframe.

Rasters follow mapping.conventions (row 0 = front, column 0 = left), drawn as images.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mapping.viz.plots import colorize_road, save_figure  # noqa: E402


def plot_bev_panels(rows: list[tuple[str, dict]], truth: np.ndarray, z_true: np.ndarray, path, title: str = "") -> None:
    """One row per render (title, {classes, observed, rgb, height} over the unpadded range): colour, classes
    (unobserved black), the truth and the height error (m, unobserved blank)."""
    n = len(rows)
    fig, axes = plt.subplots(n, 4, figsize=(10, 4.6 * n), squeeze=False)
    for r, (name, bev) in enumerate(rows):
        obs = bev["observed"]
        err = np.where(obs, bev["height"] - z_true, np.nan)
        panels = [(bev["rgb"] * obs[..., None], f"{name}: colour"), (colorize_road(bev["classes"]), f"{name}: classes"),
                  (colorize_road(np.where(obs, truth, 0)), "truth (observed)")]
        for c, (img, label) in enumerate(panels):
            axes[r, c].imshow(img)
            axes[r, c].set_title(label, fontsize=9)
        im = axes[r, 3].imshow(err, cmap="coolwarm", vmin=-0.1, vmax=0.1)
        axes[r, 3].set_title("z error (m)", fontsize=9)
        fig.colorbar(im, ax=axes[r, 3], fraction=0.08)
        for ax in axes[r]:
            ax.set_xticks([])
            ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
