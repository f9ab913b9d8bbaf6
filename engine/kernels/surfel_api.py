"""What every surfel renderer shares: input checks, the view batch and the render output.

The warp renderer (engine.kernels.surfel_raster.render_surfels) and its pure-torch twin
(engine.kernels.surfel_twin._render_surfels) both validate with `check_surfels`, turn camera
records into a `ViewBatch` with `make_views` and return a `RenderOutput`. Conventions:
surfel parameters as in engine.kernels.surfel_math, cameras as in
engine.kernels.surfel_cameras; outputs channel-last (V, H, W[, C]), row i / column j is the
pixel centred at (j + 0.5, i + 0.5).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import torch

from engine.kernels.launch import StructArgs, desc, wp_float
from engine.kernels.surfel_cameras import Cameras, OrthoCameras, PerspectiveCameras
from engine.kernels.surfel_math import ALPHA_MIN, TILE, splat_funcs

MAX_TILE_IDS = 2**31 - 1  # tile id must fit the upper half of an int64 sort key
COVERED = 0.5 * ALPHA_MIN  # alpha is 0 or >= 1/255 (the first contributor has T = 1): depth is defined above


@dataclass(frozen=True)
class RenderOutput:
    """Per-pixel render of V views."""

    features: torch.Tensor  # (V, H, W, C) composited features over a zero background
    depth: torch.Tensor  # (V, H, W) expected depth in metres (camera z), 0 where alpha == 0
    alpha: torch.Tensor  # (V, H, W) accumulated opacity, 1 - final transmittance
    median_depth: torch.Tensor  # (V, H, W) depth where transmittance first drops to <= 0.5; no gradient


@dataclass(frozen=True)
class ViewBatch:
    """Everything the kernels need about the views of one render call (tensors in the surfels' dtype)."""

    w2c: torch.Tensor  # (V, 4, 4) world -> camera
    intr: torch.Tensor  # (V, 4) fx, fy, cx, cy in pixels (ortho: 1/mpp, 1/mpp, W/2, H/2)
    ortho: bool
    width: int
    height: int
    near: float
    far: float

    @property
    def num_views(self) -> int:
        return int(self.w2c.shape[0])

    @property
    def tiles_x(self) -> int:
        return (self.width + TILE - 1) // TILE

    @property
    def tiles_y(self) -> int:
        return (self.height + TILE - 1) // TILE

    @property
    def tiles_per_view(self) -> int:
        return self.tiles_x * self.tiles_y

    @property
    def config(self) -> tuple:
        """What fixes the shapes of a render call's buffers besides N and C (the camera setup)."""
        return (str(self.w2c.device), self.ortho, self.num_views, self.width, self.height)

    def depth_key(self) -> tuple[int, int]:
        """(float32 bits of near, D): depth key = bits(float32 depth) - bits(near) fits D bits."""
        bits = lambda x: struct.unpack("<i", struct.pack("<f", x))[0]  # noqa: E731
        base = bits(max(self.near, 0.0))
        return base, max(1, (bits(min(self.far, 3.0e38)) - base).bit_length())

    def args(self) -> StructArgs:
        """The `Views` struct argument of the kernels."""
        return StructArgs(splat_funcs(wp_float(self.w2c.dtype)).Views, w2c=desc(self.w2c, 16), intr=desc(self.intr, 4),
                          ortho=int(self.ortho), near=self.near, far=self.far, width=self.width, height=self.height,
                          tiles_x=self.tiles_x, tiles_per_view=self.tiles_per_view)


def surfel_args(means, quats, scales, opacities) -> StructArgs:
    """The `Surfels` struct argument of the kernels (contiguous tensors of one float dtype)."""
    return StructArgs(splat_funcs(wp_float(means.dtype)).Surfels, means=desc(means, 3), quats=desc(quats, 4),
                      scales=desc(scales, 2), opacities=desc(opacities))


def make_views(cameras: Cameras, dtype: torch.dtype, device) -> ViewBatch:
    if isinstance(cameras, PerspectiveCameras):
        ortho = False
    elif isinstance(cameras, OrthoCameras):
        ortho = True
    else:
        raise TypeError(f"cameras must be PerspectiveCameras or OrthoCameras, got {type(cameras).__name__}")
    w2c, intr = cameras.view_params(dtype, device)
    views = ViewBatch(w2c, intr, ortho, int(cameras.width), int(cameras.height), float(cameras.near),
                      float(cameras.far))
    if views.num_views * views.tiles_per_view > MAX_TILE_IDS:
        raise ValueError(f"cameras: {views.num_views} views of {views.tiles_per_view} tiles exceed the sort key")
    return views


def check_surfels(means, quats, scales, opacities, features) -> None:
    """Shapes, dtypes and devices of the surfel tensors (ValueError / TypeError naming the argument)."""
    args = {"means": means, "quats": quats, "scales": scales, "opacities": opacities, "features": features}
    for name, t in args.items():
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"means must be (N, 3), got {tuple(means.shape)}")
    n = means.shape[0]
    for name, shape in (("quats", (n, 4)), ("scales", (n, 2)), ("opacities", (n,))):
        if tuple(args[name].shape) != shape:
            raise ValueError(f"{name} must be {shape} for N={n} surfels, got {tuple(args[name].shape)}")
    if features.ndim != 2 or features.shape[0] != n or features.shape[1] < 1:
        raise ValueError(f"features must be (N={n}, C>=1), got {tuple(features.shape)}")
    if means.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"means must be float32 or float64, got {means.dtype}")
    for name, t in args.items():
        if t.dtype != means.dtype:
            raise TypeError(f"{name} must have the dtype of means ({means.dtype}), got {t.dtype}")
        if t.device != means.device:
            raise ValueError(f"{name} must be on the device of means ({means.device}), got {t.device}")


def finish_render(feat, dsum, alpha, median) -> RenderOutput:
    """The twin's normalisation of the depth sum (the kernels do the same per pixel)."""
    # alpha is 0 or at least 1/255 (the first contributor has T = 1), so the threshold is exact
    covered = alpha > COVERED
    depth = torch.where(covered, dsum / torch.where(covered, alpha, torch.ones_like(alpha)), torch.zeros_like(dsum))
    return RenderOutput(feat, depth, alpha, median)
