"""Pictures for people: camera mosaics, coloured label images, BEV map plots.

BEV images follow mapping.conventions: row 0 is the front (x = +30 m), column 0
the left (y = +15 m); plots draw ego x upwards and ego y to the left.
"""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mapping.conventions import BEV, MAP_CLASS_NAMES, BevGrid  # noqa: E402
from mapping.data.io import atomic_write_bytes  # noqa: E402
from mapping.data.records import VectorMap  # noqa: E402
from mapping.semantics.taxonomy import FINE_TO_ROAD_LUT  # noqa: E402

# mask, lane marking, crosswalk, road, outside, background
ROAD_COLOURS = np.array(
    [[0, 0, 0], [255, 255, 255], [255, 170, 0], [90, 90, 100], [70, 160, 70], [150, 110, 200]], dtype=np.uint8
)
MAP_COLOURS = ("tab:orange", "tab:blue", "tab:red", "tab:green")  # divider, ped_crossing, boundary, centerline
MOSAIC_ORDER = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)


def colorize_road(road: np.ndarray) -> np.ndarray:
    """Road classes (H, W) -> RGB (H, W, 3) uint8."""
    return ROAD_COLOURS[np.clip(road, 0, len(ROAD_COLOURS) - 1)]


def colorize_fine(fine: np.ndarray) -> np.ndarray:
    return colorize_road(FINE_TO_ROAD_LUT[fine])


def camera_mosaic(images: dict[str, np.ndarray], order=MOSAIC_ORDER) -> np.ndarray:
    """Tile per-camera images (H, W, 3) into the nuScenes 2 x 3 layout; a missing camera stays black."""
    some = next(iter(images.values()))
    h, w = some.shape[:2]
    rows = []
    for names in order:
        tiles = [images.get(n, np.zeros_like(some)) for n in names]
        rows.append(np.concatenate([t if t.ndim == 3 else np.repeat(t[..., None], 3, -1) for t in tiles], axis=1))
    out = np.concatenate(rows, axis=0)
    assert out.shape[:2] == (h * len(order), w * len(order[0]))
    return out


def plot_bev(ax, vmap: VectorMap, background: np.ndarray | None = None, grid: BevGrid = BEV, title: str = "",
             colour: str | None = None, lw: float = 1.5, legend: bool = True) -> None:  # fmt: skip
    """Draw map elements in ego metres (x up, y left) over an optional BEV RGB raster of `grid`
    (class colours, or one `colour` for all)."""
    if background is not None:
        # raster row 0 = x_max at the top, column 0 = y_max at the left: exactly this extent
        ax.imshow(background, extent=(grid.y_range[1], grid.y_range[0], grid.x_range[0], grid.x_range[1]))
    for e in vmap.elements:
        ax.plot(e.points[:, 1], e.points[:, 0], color=colour or MAP_COLOURS[int(e.cls)], lw=lw)
    ax.set_xlim(grid.y_range[1], grid.y_range[0])
    ax.set_ylim(grid.x_range[0], grid.x_range[1])
    ax.set_aspect("equal")
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, forward)")
    if title:
        ax.set_title(title, fontsize=9)
    if legend:
        handles = [plt.Line2D([], [], color=c, label=n) for c, n in zip(MAP_COLOURS, MAP_CLASS_NAMES)]
        ax.legend(handles=handles, loc="lower right", fontsize=7)


def save_figure(fig, path) -> None:
    """Write a figure atomically (format from the suffix) and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
