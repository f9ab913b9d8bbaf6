"""Synthetic padded BEV class maps with known map elements, painted with OpenCV.

The scene is a gently curved three-lane road along x (centre y = 0.002 x^2, radius
250 m) in the ego frame: curbs at +-5.5 m with sidewalk to +-9.5 m and unobserved
land (mask) beyond; a solid divider at +1.83 m, a dashed one (3 m dash, 6 m gap) at
-1.83 m, an edge line 0.35 m inside the right curb (must be dropped: it lies along the
boundary), a zebra crosswalk of ten 0.5 m stripes at x in [13, 17] m where the lines
pause, a lane-marking-labelled arrow (5 m, 1.4 m head) in the left lane, a parked car
(mask) over the left curb, jittered curbs and noise blobs of every kind. Truth is in
ego metres, clipped to the BEV range, from the same points the painting used.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import shapely

from mapping.conventions import PSEUDO_LABEL_PAD_PX, BevGrid, RoadClass, pseudo_label_grid

CURB = 5.5
SIDEWALK = 9.5
SOLID, DASHED, EDGE = 1.833, -1.833, -CURB + 0.35
LINE_WIDTH = 0.15
CROSS_X = (13.0, 17.0)
STRIPES = [(-4.75 + k, -4.25 + k) for k in range(10)]
CAR_X, CAR_O = (-26.0, -21.5), (4.6, 6.5)
ARROW_X, ARROW_O = (-12.0, -7.0), 3.667


def centre_y(x: np.ndarray) -> np.ndarray:
    return 0.002 * np.asarray(x) ** 2


def along(offset: float, x0: float, x1: float, step: float = 0.25) -> np.ndarray:
    """(N, 2) ego xy of the curve at lateral offset `offset` for x in [x0, x1]."""
    x = np.linspace(x0, x1, max(2, int(np.ceil((x1 - x0) / step)) + 1))
    return np.stack([x, centre_y(x) + offset], axis=1)


@dataclass(frozen=True)
class BevScene:
    class_map: np.ndarray  # (H + 2 pad, W + 2 pad) uint8 RoadClass
    observed: np.ndarray  # same shape, bool: rendered (everything but the land beyond the sidewalk)
    grid: BevGrid  # unpadded BEV grid
    pad_px: int
    dividers: list[np.ndarray]  # truth, ego metres, clipped to the BEV range
    crossings: list[np.ndarray]  # closed polygons
    boundaries: list[np.ndarray]  # the parts not hidden by the car
    edge_line: list[np.ndarray]  # painted lane marking that must not become a divider
    arrow_xy: np.ndarray  # (2,) centre of the arrow
    car: np.ndarray  # (4, 2) corners
    true_observed: np.ndarray  # (H, W) bool over the unpadded grid, noise-free


class _Painter:
    """Paints ego-frame shapes into a padded raster, sub-pixel exact (cv2 fixed point)."""

    SHIFT = 4

    def __init__(self, grid: BevGrid, image: np.ndarray):
        self.grid, self.image = grid, image

    def _pts(self, xy: np.ndarray) -> np.ndarray:
        rc = self.grid.xy_to_pixel(xy) - 0.5  # OpenCV puts pixel centres on integers
        return np.round(rc[:, ::-1] * (1 << self.SHIFT)).astype(np.int32)

    def polygon(self, xy: np.ndarray, cls: int) -> None:
        cv2.fillPoly(self.image, [self._pts(xy)], int(cls), cv2.LINE_8, self.SHIFT)

    def line(self, xy: np.ndarray, width_m: float, cls: int) -> None:
        t = max(1, int(round(width_m / self.grid.resolution)))
        cv2.polylines(self.image, [self._pts(xy)], False, int(cls), t, cv2.LINE_8, self.SHIFT)

    def disk(self, xy: tuple[float, float], radius_m: float, cls: int) -> None:
        c = tuple(int(v) for v in self._pts(np.asarray([xy], float))[0])
        r = int(radius_m / self.grid.resolution * (1 << self.SHIFT))
        cv2.circle(self.image, c, r, int(cls), -1, cv2.LINE_8, self.SHIFT)


def _band(o0: float, o1: float, x0: float, x1: float) -> np.ndarray:
    return np.vstack([along(o0, x0, x1), along(o1, x0, x1)[::-1]])


def _clip(lines: list[np.ndarray], grid: BevGrid) -> list[np.ndarray]:
    window = shapely.box(grid.x_range[0], grid.y_range[0], grid.x_range[1], grid.y_range[1])
    out = []
    for p in lines:
        for part in shapely.get_parts(shapely.intersection(shapely.LineString(p), window)):
            if isinstance(part, shapely.LineString) and part.length > 0:
                out.append(np.asarray(part.coords))
    return out


def _car_corners() -> np.ndarray:
    cx, co = np.mean(CAR_X), np.mean(CAR_O)
    c = np.array([cx, centre_y(cx) + co])
    half = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [(CAR_X[1] - CAR_X[0]) / 2, (CAR_O[1] - CAR_O[0]) / 2]
    a = np.radians(3.0)  # parked slightly askew
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return c + half @ rot.T


def _arrow(x0: float, x1: float, o: float) -> np.ndarray:
    """Straight arrow of the synthetic world's size: 0.36 m shaft, 1.4 m x 1.4 m head."""
    xs = np.array([x0, x1 - 1.4, x1 - 1.4, x1, x1 - 1.4, x1 - 1.4, x0])
    ys = np.array([-0.18, -0.18, -0.7, 0.0, 0.7, 0.18, 0.18]) + o
    return np.stack([xs, centre_y(xs) + ys], axis=1)


def _paint_junction(paint: "_Painter", padded: BevGrid) -> None:
    """A straight road crossing at x = 0 (7 m wide, 3 m sidewalks, dashed centre line),
    painted over the scene. Its elements are not in the scene's truth: benchmarks only."""
    y0, y1 = padded.y_range[0] - 1.0, padded.y_range[1] + 1.0

    def band(x0: float, x1: float) -> np.ndarray:
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])

    paint.polygon(band(-6.5, 6.5), RoadClass.OUTSIDE)
    paint.polygon(band(-3.5, 3.5), RoadClass.ROAD)
    paint.polygon(_band(-CURB, CURB, -6.5, 6.5), RoadClass.ROAD)
    for y in np.arange(y0, y1, 9.0):
        if abs(y - centre_y(0.0)) > CURB + 1.0:
            paint.line(np.array([[0.0, y], [0.0, y + 3.0]]), LINE_WIDTH, RoadClass.LANE_MARKING)


def make_scene(
    seed: int = 0,
    grid: BevGrid | None = None,
    pad_px: int = PSEUDO_LABEL_PAD_PX,
    noise: bool = True,
    junction: bool = False,
) -> BevScene:
    """The scene; junction=True adds a crossing road (without truth) for benchmarks."""
    grid = grid or pseudo_label_grid()
    padded = grid.padded(pad_px)
    rng = np.random.default_rng(seed)
    x0, x1 = padded.x_range[0] - 1.0, padded.x_range[1] + 1.0
    image = np.full(padded.shape, int(RoadClass.MASK), np.uint8)
    paint = _Painter(padded, image)
    paint.polygon(_band(-SIDEWALK, SIDEWALK, x0, x1), RoadClass.OUTSIDE)
    paint.polygon(_band(-CURB, CURB, x0, x1), RoadClass.ROAD)
    ideal = image.copy()
    if noise:  # curb jitter: bumps of either class across both curbs
        for side in (-1, 1):
            for x in rng.uniform(x0, x1, 60):
                o = side * (CURB + rng.uniform(-0.12, 0.12))
                cls = RoadClass.ROAD if rng.random() < 0.5 else RoadClass.OUTSIDE
                paint.disk((x, centre_y(x) + o), rng.uniform(0.05, 0.15), cls)
    pieces = [(x0, CROSS_X[0] - 1.0), (CROSS_X[1] + 1.0, x1)]
    solid = [along(SOLID, a, b) for a, b in pieces]
    edge = [along(EDGE, a, b) for a, b in pieces]
    for p in solid + edge:
        paint.line(p, LINE_WIDTH, RoadClass.LANE_MARKING)
    dash_starts = np.arange(-33.0, x1, 9.0)
    dashes = [along(DASHED, s, s + 3.0) for s in dash_starts if s + 3.0 <= CROSS_X[0] - 1.0 or s >= CROSS_X[1] + 1.0]
    for d in dashes:
        paint.line(d, LINE_WIDTH, RoadClass.LANE_MARKING)
    before = [s for s in dash_starts if s + 3.0 <= CROSS_X[0] - 1.0]
    after = [s for s in dash_starts if s >= CROSS_X[1] + 1.0 and s + 3.0 <= x1]
    dashed = [along(DASHED, before[0], before[-1] + 3.0), along(DASHED, after[0], after[-1] + 3.0)]
    for o0, o1 in STRIPES:
        stripe = np.array([[CROSS_X[0], o0], [CROSS_X[1], o0], [CROSS_X[1], o1], [CROSS_X[0], o1]])
        stripe[:, 1] += centre_y(stripe[:, 0])
        paint.polygon(stripe, RoadClass.CROSSWALK)
    (xa, xb), oa, ob = CROSS_X, STRIPES[0][0], STRIPES[-1][1]
    cw = np.array([[xa, oa], [xb, oa], [xb, ob], [xa, ob], [xa, oa]])
    cw[:, 1] += centre_y(cw[:, 0])
    if junction:
        _paint_junction(paint, padded)
        _paint_junction(_Painter(padded, ideal), padded)
    paint.polygon(_arrow(*ARROW_X, ARROW_O), RoadClass.LANE_MARKING)
    car = _car_corners()
    paint.polygon(car, RoadClass.MASK)
    ideal_painter = _Painter(padded, ideal)
    ideal_painter.polygon(car, RoadClass.MASK)
    if noise:
        paint.disk((-3.0, centre_y(-3.0) + 0.0), 0.3, RoadClass.OUTSIDE)  # enclosed by road
        paint.disk((5.0, centre_y(5.0) + 7.5), 0.4, RoadClass.ROAD)  # enclosed by outside
        paint.disk((24.0, centre_y(24.0) + 0.0), 0.25, RoadClass.MASK)  # enclosed by road
        paint.disk((-8.0, centre_y(-8.0) - 7.5), 0.4, RoadClass.BACKGROUND)  # enclosed by outside
        paint.disk((2.0, centre_y(2.0) + 3.6), 0.3, RoadClass.CROSSWALK)  # stray crosswalk blob
        cx = CAR_X[1] + 0.15  # road-coloured patch on the sidewalk next to the car
        patch = np.array([[cx, 6.0], [cx + 0.5, 6.0], [cx + 0.5, 6.5], [cx, 6.5]]) + [0, centre_y(cx)]
        paint.polygon(patch, RoadClass.ROAD)
        for _ in range(25):  # lane-marking speckle
            x, o = rng.uniform(x0, x1), rng.choice([-3.667, 0.0, 3.667]) + rng.uniform(-1.2, 1.2)
            paint.disk((x, centre_y(x) + o), rng.uniform(0.04, 0.1), RoadClass.LANE_MARKING)
    # rendered = where surfels are (not the land beyond the sidewalk): the car and the
    # mask-class noise are rendered too, with the mask class
    ideal_obs = (ideal != RoadClass.MASK)[pad_px:-pad_px, pad_px:-pad_px]
    observed = ideal != RoadClass.MASK
    _Painter(padded, observed.view(np.uint8)).polygon(car, 1)
    boundaries = [
        along(CURB, x0, CAR_X[0] - 0.3),
        along(CURB, CAR_X[1] + 0.3, x1),
        along(-CURB, x0, x1),
    ]
    return BevScene(
        class_map=image,
        observed=observed,
        grid=grid,
        pad_px=pad_px,
        dividers=_clip(solid + dashed, grid),
        crossings=[cw],
        boundaries=_clip(boundaries, grid),
        edge_line=_clip(edge, grid),
        arrow_xy=np.array([np.mean(ARROW_X), centre_y(np.mean(ARROW_X)) + ARROW_O]),
        car=car,
        true_observed=ideal_obs,
    )


def resample(points: np.ndarray, step: float = 0.05) -> np.ndarray:
    """Points every `step` metres along a polyline (or closed polygon ring)."""
    line = shapely.LineString(points)
    n = max(2, int(np.ceil(line.length / step)) + 1)
    return np.asarray(shapely.get_coordinates(shapely.line_interpolate_point(line, np.linspace(0, line.length, n))))


def directed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of every point of dense polyline a to polyline b (exact, via shapely)."""
    return shapely.distance(shapely.points(resample(a)), shapely.LineString(b))


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean Chamfer distance of two polylines (mean of the two directed means), metres."""
    return 0.5 * (directed(a, b).mean() + directed(b, a).mean())
