"""The project's conventions, decided once. Every size elsewhere is derived from here.

Frames (all right-handed, metres, radians):
- ego frame: x forward, y left, z up; origin on the ground below the rear axle.
- world frame: a location's fixed frame, z up.
- camera frame: OpenCV (x right, y down, z forward); intrinsics K map camera
  coordinates to pixels with pixel centres at integer + 0.5.
- poses are 4x4 homogeneous matrices named ``<to>_from_<from>`` in code or
  ``ego_to_world`` in records (maps ego coordinates to world coordinates).

BEV rasters: row index grows with -x (row 0 is the front edge x = +30 m), column
index grows with -y (column 0 is the left edge y = +15 m), so that a plotted BEV
image shows the road ahead at the top and the left side on the left. Pixel (r, c)
covers x in [x_max - (r+1) s, x_max - r s), y in [y_max - (c+1) s, y_max - c s).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np


class MapClass(enum.IntEnum):
    """Vector map element classes, in the order the model and evaluator use."""

    DIVIDER = 0
    PED_CROSSING = 1
    BOUNDARY = 2


MAP_CLASS_NAMES: tuple[str, ...] = ("divider", "ped_crossing", "boundary")
POLYGON_CLASSES: frozenset[int] = frozenset({int(MapClass.PED_CROSSING)})
# Optional fourth element class (data.centerlines, mapping.labels.centerline): lane centrelines,
# polylines in the driving direction. Not a MapClass: the three map classes stay the default task.
CENTERLINE_CLASS = 3
ELEMENT_CLASS_NAMES: tuple[str, ...] = MAP_CLASS_NAMES + ("centerline",)  # every class id an element may carry


class RoadClass(enum.IntEnum):
    """The 6-class road taxonomy used for PV and BEV semantics."""

    MASK = 0  # not road related, dynamic or unobserved: excluded from losses
    LANE_MARKING = 1
    CROSSWALK = 2
    ROAD = 3
    OUTSIDE = 4  # curb, sidewalk, terrain, driveway
    BACKGROUND = 5


ROAD_CLASS_NAMES: tuple[str, ...] = ("mask", "lane_marking", "crosswalk", "road", "outside", "background")
NUM_ROAD_CLASSES = len(ROAD_CLASS_NAMES)

NUM_POINTS = 20  # L: points per model element
MIN_SUBSEGMENT_POINTS = 4  # L_m: shortest kept run when a polyline is split by a mask
EVAL_RESAMPLE_POINTS = 100
EVAL_THRESHOLDS_M: tuple[float, ...] = (0.5, 1.0, 1.5)


@dataclass(frozen=True)
class BevGrid:
    """An axis-aligned raster over the ego-frame BEV range.

    x_range / y_range are (min, max) in metres; resolution is metres per pixel.
    """

    x_range: tuple[float, float] = (-30.0, 30.0)
    y_range: tuple[float, float] = (-15.0, 15.0)
    resolution: float = 0.05

    def __post_init__(self) -> None:
        for name in ("x_range", "y_range"):
            lo, hi = getattr(self, name)
            if not hi > lo:
                raise ValueError(f"BevGrid.{name} must be (min, max) with max > min, got {(lo, hi)}")
        if not self.resolution > 0:
            raise ValueError(f"BevGrid.resolution must be > 0 m/px, got {self.resolution}")
        for name, (lo, hi) in (("x_range", self.x_range), ("y_range", self.y_range)):
            n = (hi - lo) / self.resolution
            if abs(n - round(n)) > 1e-6:
                raise ValueError(f"BevGrid.{name} extent {hi - lo} m is not a whole number of {self.resolution} m pixels")

    @property
    def height(self) -> int:
        """Rows, along x."""
        return int(round((self.x_range[1] - self.x_range[0]) / self.resolution))

    @property
    def width(self) -> int:
        """Columns, along y."""
        return int(round((self.y_range[1] - self.y_range[0]) / self.resolution))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def pixels_per_metre(self) -> float:
        return 1.0 / self.resolution

    def padded(self, pad_px: int) -> "BevGrid":
        """The same grid grown by pad_px pixels on every side."""
        m = pad_px * self.resolution
        return BevGrid(
            (self.x_range[0] - m, self.x_range[1] + m), (self.y_range[0] - m, self.y_range[1] + m), self.resolution
        )

    def with_resolution(self, resolution: float) -> "BevGrid":
        return BevGrid(self.x_range, self.y_range, resolution)

    def xy_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """Ego xy (..., 2) in metres -> continuous (row, col) (..., 2); pixel centres at k + 0.5."""
        xy = np.asarray(xy, dtype=np.float64)
        row = (self.x_range[1] - xy[..., 0]) / self.resolution
        col = (self.y_range[1] - xy[..., 1]) / self.resolution
        return np.stack([row, col], axis=-1)

    def pixel_to_xy(self, rc: np.ndarray) -> np.ndarray:
        """Continuous (row, col) (..., 2) -> ego xy (..., 2) in metres (inverse of xy_to_pixel)."""
        rc = np.asarray(rc, dtype=np.float64)
        x = self.x_range[1] - rc[..., 0] * self.resolution
        y = self.y_range[1] - rc[..., 1] * self.resolution
        return np.stack([x, y], axis=-1)

    def cell_centres_xy(self) -> np.ndarray:
        """(H, W, 2) ego xy of every pixel centre."""
        r, c = np.meshgrid(np.arange(self.height) + 0.5, np.arange(self.width) + 0.5, indexing="ij")
        return self.pixel_to_xy(np.stack([r, c], axis=-1))

    def contains(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy)
        return (
            (xy[..., 0] >= self.x_range[0])
            & (xy[..., 0] <= self.x_range[1])
            & (xy[..., 1] >= self.y_range[0])
            & (xy[..., 1] <= self.y_range[1])
        )


BEV = BevGrid()  # the BEV range of the map task
PSEUDO_LABEL_RESOLUTION = 0.05  # 20 px/m: BEV render and post-processing
PSEUDO_LABEL_PAD_PX = 80  # margin rendered around the range before post-processing
MODEL_BEV_RESOLUTION = 0.3  # 200 x 100 model BEV grid for the R50 preset
DICE_LOSS_SHAPE = (256, 128)  # (along x, along y) raster of the rendered Dice loss
DICE_COST_SHAPE = (128, 64)  # raster of the Dice assignment cost
MASK_SPLIT_SHAPE = (256, 128)  # mask raster used to split predictions (rows along x)


def pseudo_label_grid() -> BevGrid:
    return BEV.with_resolution(PSEUDO_LABEL_RESOLUTION)


def model_bev_grid(resolution: float = MODEL_BEV_RESOLUTION) -> BevGrid:
    return BEV.with_resolution(resolution)


def normalize_points(xy: np.ndarray, grid: BevGrid = BEV) -> np.ndarray:
    """Ego xy in metres -> [0, 1]^2 over the BEV range (x then y), as the model's point head uses."""
    xy = np.asarray(xy, dtype=np.float64)
    out = np.empty_like(xy)
    out[..., 0] = (xy[..., 0] - grid.x_range[0]) / (grid.x_range[1] - grid.x_range[0])
    out[..., 1] = (xy[..., 1] - grid.y_range[0]) / (grid.y_range[1] - grid.y_range[0])
    return out


def denormalize_points(uv: np.ndarray, grid: BevGrid = BEV) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64)
    out = np.empty_like(uv)
    out[..., 0] = uv[..., 0] * (grid.x_range[1] - grid.x_range[0]) + grid.x_range[0]
    out[..., 1] = uv[..., 1] * (grid.y_range[1] - grid.y_range[0]) + grid.y_range[0]
    return out
