"""Camera records for the surfel renderer: batched pinhole and orthographic (BEV) views.

Frames and units (metres, pixels):
- PerspectiveCameras use the OpenCV camera frame (x right, y down, z forward). The pixel
  of camera point (X, Y, Z) is (fx X / Z + cx, fy Y / Z + cy); pixel (row i, col j) has
  its centre at (j + 0.5, i + 0.5), as in mapping.conventions. Depth is camera Z.
- OrthoCameras have a camera frame with x along image columns, y along image rows and
  z the viewing direction; its origin is the image centre. The pixel of camera point
  (X, Y, Z) is (X / mpp + W / 2, Y / mpp + H / 2); depth is Z. `OrthoCameras.bev` builds
  the looking-down camera whose raster matches mapping.conventions.BevGrid exactly
  (row 0 at x_max, column 0 at y_max).

Every view of one record shares the image size and the depth range (near, far). The
tensors may be float32 or float64; the renderer casts them to the surfels' dtype and
device (keep them on the surfels' device: a host-to-device copy blocks) and memoises the
result on the record (recomputed if a tensor is changed in place). Keep
world coordinates local (tens to hundreds of metres): float32 poses of coordinates of
kilometres lose millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mapping.conventions import BevGrid


def _check_tensor(name: str, t, shape_tail: tuple[int, ...]) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.ndim != 1 + len(shape_tail) or tuple(t.shape[1:]) != shape_tail or t.shape[0] < 1:
        raise ValueError(f"{name} must have shape (V>=1, {', '.join(map(str, shape_tail))}), got {tuple(t.shape)}")
    if t.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"{name} must be float32 or float64, got {t.dtype}")


def _as_f64(x) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().to("cpu", torch.float64)
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def _cached_view_params(cams, sources: tuple, dtype: torch.dtype, device, make):
    """view_params memoised on the (frozen) camera record, keyed by dtype, device and the source
    tensors' version counters (an in-place change of a source tensor recomputes them)."""
    cache = cams.__dict__.get("_view_params")
    if cache is None:
        cache = {}
        object.__setattr__(cams, "_view_params", cache)
    key = (dtype, device, *(t._version for t in sources))
    hit = cache.get(key)
    if hit is None:
        cache.clear()  # one entry per (dtype, device) in practice; stale versions go
        hit = cache[key] = make()
    return hit


def _check_size(owner: str, width: int, height: int, near: float, far: float, min_near: float) -> None:
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, (int, np.integer)) or v <= 0:
            raise ValueError(f"{owner}.{name} must be a positive int, got {v!r}")
    if not (near >= min_near and far > near):
        raise ValueError(f"{owner} needs {min_near} <= near < far, got near={near}, far={far}")


@dataclass(frozen=True)
class PerspectiveCameras:
    """V pinhole views of one image size. Skew (K[0, 1]) is ignored."""

    intrinsics: torch.Tensor  # (V, 3, 3) K in pixels
    world_to_cam: torch.Tensor  # (V, 4, 4) world -> OpenCV camera
    width: int
    height: int
    near: float = 0.1  # metres; surfels whose cut-off disc crosses it are culled
    far: float = 200.0  # metres; surfels with centre depth beyond it are culled

    def __post_init__(self) -> None:
        _check_tensor("PerspectiveCameras.intrinsics", self.intrinsics, (3, 3))
        _check_tensor("PerspectiveCameras.world_to_cam", self.world_to_cam, (4, 4))
        if self.intrinsics.shape[0] != self.world_to_cam.shape[0]:
            raise ValueError(
                f"PerspectiveCameras: intrinsics has {self.intrinsics.shape[0]} views, "
                f"world_to_cam has {self.world_to_cam.shape[0]}"
            )
        if self.intrinsics.device != self.world_to_cam.device:
            raise ValueError("PerspectiveCameras: intrinsics and world_to_cam must be on one device")
        _check_size("PerspectiveCameras", self.width, self.height, self.near, self.far, min_near=1e-6)

    @property
    def num_views(self) -> int:
        return int(self.world_to_cam.shape[0])

    @classmethod
    def from_cam_to_world(cls, intrinsics, cam_to_world, width: int, height: int, *, near: float = 0.1,
                          far: float = 200.0, device="cpu", dtype=torch.float32) -> "PerspectiveCameras":
        """From numpy/torch K (V, 3, 3) and camera-to-world poses (V, 4, 4)."""
        k, c2w = _as_f64(intrinsics), _as_f64(cam_to_world)
        return cls(k.to(device, dtype), torch.linalg.inv(c2w).to(device, dtype), int(width), int(height), near, far)

    def view_params(self, dtype: torch.dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
        """(world_to_cam (V, 4, 4), (fx, fy, cx, cy) (V, 4)) as contiguous tensors of dtype on device (read-only)."""

        def make():
            k = self.intrinsics.to(device, dtype)
            intr = torch.stack([k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2]], dim=-1).contiguous()
            return self.world_to_cam.to(device, dtype).contiguous(), intr

        return _cached_view_params(self, (self.intrinsics, self.world_to_cam), dtype, device, make)


@dataclass(frozen=True)
class OrthoCameras:
    """V orthographic views of one image size and resolution."""

    world_to_cam: torch.Tensor  # (V, 4, 4) world -> ortho camera frame (see module docstring)
    metres_per_pixel: float
    width: int
    height: int
    near: float = 0.0  # metres of depth (camera z); surfels whose cut-off disc reaches it are culled
    far: float = 1000.0

    def __post_init__(self) -> None:
        _check_tensor("OrthoCameras.world_to_cam", self.world_to_cam, (4, 4))
        if not self.metres_per_pixel > 0:
            raise ValueError(f"OrthoCameras.metres_per_pixel must be > 0, got {self.metres_per_pixel}")
        _check_size("OrthoCameras", self.width, self.height, self.near, self.far, min_near=0.0)

    @property
    def num_views(self) -> int:
        return int(self.world_to_cam.shape[0])

    @classmethod
    def bev(cls, ego_to_world, grid: BevGrid, *, camera_height: float = 50.0, depth_range: float = 100.0,
            device="cpu", dtype=torch.float32) -> "OrthoCameras":
        """Looking-down cameras over `grid` (ego frame) for V ego poses (V, 4, 4) or one (4, 4).

        The camera sits camera_height metres above the ego origin; depth = camera_height - z_ego,
        so ground at z = 0 renders at depth camera_height. Surfels with depth outside
        (0, depth_range) are culled.
        """
        e2w = np.asarray(ego_to_world, dtype=np.float64)
        if e2w.shape == (4, 4):
            e2w = e2w[None]
        if e2w.ndim != 3 or e2w.shape[1:] != (4, 4):
            raise ValueError(f"ego_to_world must be (4, 4) or (V, 4, 4), got {e2w.shape}")
        xc = 0.5 * (grid.x_range[0] + grid.x_range[1])
        yc = 0.5 * (grid.y_range[0] + grid.y_range[1])
        # camera x = -(y - yc) (columns grow with -y), y = -(x - xc) (rows grow with -x), z = h - z
        cam_from_ego = np.array(
            [[0.0, -1.0, 0.0, yc], [-1.0, 0.0, 0.0, xc], [0.0, 0.0, -1.0, camera_height], [0.0, 0.0, 0.0, 1.0]]
        )
        w2c = cam_from_ego[None] @ np.linalg.inv(e2w)
        return cls(
            torch.as_tensor(w2c).to(device, dtype), float(grid.resolution), grid.width, grid.height, 0.0, depth_range
        )

    def view_params(self, dtype: torch.dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
        """(world_to_cam (V, 4, 4), (fx, fy, cx, cy) (V, 4)) with fx = fy = 1 / mpp, (cx, cy) the image centre
        (read-only)."""

        def make():
            # filled on the device: a tensor built from a Python list would be a blocking host copy
            intr = torch.full((self.num_views, 4), 1.0 / self.metres_per_pixel, dtype=dtype, device=device)
            intr[:, 2] = 0.5 * self.width
            intr[:, 3] = 0.5 * self.height
            return self.world_to_cam.to(device, dtype).contiguous(), intr

        return _cached_view_params(self, (self.world_to_cam,), dtype, device, make)


Cameras = PerspectiveCameras | OrthoCameras
