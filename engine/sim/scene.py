"""What the sensor simulator renders: a static world plus the moving parts of one instant.

Frames and units: world frame, metres, z up. Raster index [iy, ix] covers world
x in [origin[0] + ix * res, origin[0] + (ix + 1) * res) and y likewise with iy,
so texel centres lie at origin + (index + 0.5) * res. Height samples sit on the
grid vertices origin + index * height_resolution.

The ground is the triangulated height grid: every cell (ix, iy) .. (ix+1, iy+1)
is split along the diagonal from (ix, iy) to (ix+1, iy+1); `ground_height_at`
interpolates exactly that surface, so what the sensors see and what tests and
evaluation call "the ground" are the same function.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SKY_LABEL = 61  # fine id the cameras give rays that hit nothing: Vistas v2 'nature--sky'


@dataclass(frozen=True)
class GroundSurface:
    """The road surface and its surroundings as world-aligned rasters."""

    origin: np.ndarray  # (2,) float64 world xy of the rasters' lower corner
    resolution: float  # metres per texel of label / albedo
    label: np.ndarray  # (H, W) uint8 fine label ids (mapping.semantics.taxonomy)
    albedo: np.ndarray  # (H, W, 3) uint8 linear-ish RGB reflectance
    height_resolution: float  # metres between height samples
    height: np.ndarray  # (Hh, Wh) float32 ground z at grid vertices

    def __post_init__(self) -> None:
        if self.label.ndim != 2 or self.label.dtype != np.uint8:
            raise ValueError(f"GroundSurface.label must be (H, W) uint8, got {self.label.shape} {self.label.dtype}")
        if self.albedo.shape != (*self.label.shape, 3) or self.albedo.dtype != np.uint8:
            raise ValueError(f"GroundSurface.albedo must be {(*self.label.shape, 3)} uint8, got {self.albedo.shape}")
        if self.height.ndim != 2 or min(self.height.shape) < 2:
            raise ValueError(f"GroundSurface.height must be (Hh>=2, Wh>=2), got {self.height.shape}")

    @property
    def extent(self) -> np.ndarray:
        """(2,) world xy of the rasters' upper corner."""
        h, w = self.label.shape
        return self.origin + np.array([w, h]) * self.resolution


@dataclass(frozen=True)
class TriangleMeshes:
    """Opaque objects as one triangle soup, each face tagged with its object."""

    vertices: np.ndarray  # (V, 3) float32 world coordinates
    faces: np.ndarray  # (F, 3) int32 vertex indices, counter-clockwise seen from outside
    face_object: np.ndarray  # (F,) int32 object index
    object_label: np.ndarray  # (O,) uint8 fine label id per object
    object_albedo: np.ndarray  # (O, 3) uint8 RGB per object

    @property
    def num_objects(self) -> int:
        return int(len(self.object_label))


@dataclass(frozen=True)
class Lighting:
    """Illumination of one trip (time of day)."""

    sun_direction: np.ndarray  # (3,) unit vector pointing towards the sun, world frame
    sun_intensity: float  # direct light, 0 at night
    ambient: float  # sky light on every surface
    sky_colour: np.ndarray  # (3,) float32 in [0, 1], at the horizon
    headlights: float  # ego headlight strength (night); lights the road ahead of the ego
    exposure: float  # camera gain applied before tone mapping
    noise_std: float  # sensor noise, fraction of full scale
    shadows: bool  # cast a shadow ray towards the sun


def ground_height_at(ground: GroundSurface, xy: np.ndarray) -> np.ndarray:
    """Exact height of the triangulated ground at world xy (..., 2); clamps outside the grid."""
    xy = np.asarray(xy, dtype=np.float64)
    h = ground.height.astype(np.float64)
    u = (xy[..., 0] - ground.origin[0]) / ground.height_resolution
    v = (xy[..., 1] - ground.origin[1]) / ground.height_resolution
    u = np.clip(u, 0.0, h.shape[1] - 1 - 1e-9)
    v = np.clip(v, 0.0, h.shape[0] - 1 - 1e-9)
    ix, iy = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = u - ix, v - iy
    z00, z10 = h[iy, ix], h[iy, ix + 1]
    z01, z11 = h[iy + 1, ix], h[iy + 1, ix + 1]
    # lower triangle (fu >= fv): (0,0) (1,0) (1,1); upper: (0,0) (1,1) (0,1)
    lower = z00 + fu * (z10 - z00) + fv * (z11 - z10)
    upper = z00 + fv * (z01 - z00) + fu * (z11 - z01)
    return np.where(fu >= fv, lower, upper)
