"""Training views of a reconstruction and the per-view surfel culling box.

A view is one camera image with its road-class segmentation, pinhole intrinsics, pose
and exposure group. Everything is preloaded onto the reconstruction device as uint8 so
a step reads no file and copies nothing from the host.

Input size: resize_view fits one image, its segmentation and intrinsics to the
reconstruction's input size (recon.image_width, recon.crop_top): pixel centres at
k + 0.5 (mapping.conventions), so resizing scales K's rows exactly and cutting the top
rows shifts the principal point up by their number.

Frames: cam_to_world maps the OpenCV camera frame (x right, y down, z forward) into the
reconstruction's world frame (z up, metres; keep it local: float32 loses millimetres
kilometres from the origin). The culling box of a view lies on the ground plane: its
forward axis is the optical axis projected on xy, from cull_behind behind the camera
centre to cull_ahead ahead of it, cull_width wide.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from scipy.spatial import cKDTree

from engine.kernels.surfel_cameras import PerspectiveCameras


@dataclass(frozen=True)
class ReconViews:
    """V images of one size (tensors on one device)."""

    images: torch.Tensor  # (V, H, W, 3) uint8 RGB
    segs: torch.Tensor  # (V, H, W) uint8 road classes (0 = MASK)
    intrinsics: torch.Tensor  # (V, 3, 3) float32 K in pixels
    world_to_cam: torch.Tensor  # (V, 4, 4) float32
    exposure: tuple[int, ...]  # (V,) exposure group of each view
    cam_xy: torch.Tensor  # (V, 2) float32 camera centre on the ground plane
    cam_forward: torch.Tensor  # (V, 2) float32 unit optical axis projected on xy
    cam_centres: np.ndarray  # (V, 3) float64, for the scene extent
    num_exposures: int

    @property
    def num_views(self) -> int:
        return int(self.images.shape[0])

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    @property
    def width(self) -> int:
        return int(self.images.shape[2])

    @property
    def device(self) -> torch.device:
        return self.images.device

    def camera(self, i: int, near: float, far: float) -> PerspectiveCameras:
        return PerspectiveCameras(self.intrinsics[i : i + 1], self.world_to_cam[i : i + 1], self.width, self.height,
                                  near, far)


def _round_half_up(x: float) -> int:
    return int(np.floor(x + 0.5))


def resize_view(image: np.ndarray, seg: np.ndarray, intrinsics: np.ndarray, width: int = 0,
                crop_top: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One view at the reconstruction's input size: (image, seg, K).

    image (H, W, 3) uint8 is resized to `width` pixels wide (height H * width / W; 0 =
    unchanged) with area averaging, seg (H, W) uint8 class ids with centre-aligned nearest
    neighbours; then the top crop_top * height rows are cut (sky); both counts rounded half
    up. K maps camera rays to the output's pixels.
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    h, w = image.shape[:2]
    if seg.shape != (h, w) or seg.dtype != np.uint8:
        raise ValueError(f"seg must be {(h, w)} uint8 to match image, got {seg.shape} {seg.dtype}")
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.shape != (3, 3):
        raise ValueError(f"intrinsics must be (3, 3), got {k.shape}")
    if width < 0 or not 0.0 <= crop_top < 1.0:
        raise ValueError(f"width must be >= 0 and crop_top in [0, 1), got width={width}, crop_top={crop_top}")
    if width and width != w:
        out_h = max(1, _round_half_up(h * width / w))
        k = np.diag([width / w, out_h / h, 1.0]) @ k  # exact per-axis scales: edges stay at 0 and W, H
        shrink = width < w
        image = cv2.resize(image, (width, out_h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        seg = cv2.resize(seg, (width, out_h), interpolation=cv2.INTER_NEAREST_EXACT)
    cut = _round_half_up(crop_top * image.shape[0])
    if cut:
        image, seg = image[cut:], seg[cut:]
        k = k.copy()
        k[1, 2] -= cut
    return np.ascontiguousarray(image), np.ascontiguousarray(seg), k


def make_views(images: np.ndarray, segs: np.ndarray, intrinsics: np.ndarray, cam_to_world: np.ndarray,
               exposure: np.ndarray, device: str | torch.device = "cpu",
               num_exposures: int | None = None) -> ReconViews:
    """ReconViews from numpy arrays (validated; ValueError names the argument)."""
    images, segs = np.asarray(images), np.asarray(segs)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8 or len(images) == 0:
        raise ValueError(f"images must be (V>0, H, W, 3) uint8, got {images.shape} {images.dtype}")
    v, h, w = images.shape[:3]
    if segs.shape != (v, h, w) or segs.dtype != np.uint8:
        raise ValueError(f"segs must be {(v, h, w)} uint8 to match images, got {segs.shape} {segs.dtype}")
    k = np.asarray(intrinsics, dtype=np.float64)
    c2w = np.asarray(cam_to_world, dtype=np.float64)
    if k.shape != (v, 3, 3):
        raise ValueError(f"intrinsics must be ({v}, 3, 3), got {k.shape}")
    if c2w.shape != (v, 4, 4) or not np.all(np.isfinite(c2w)):
        raise ValueError(f"cam_to_world must be finite ({v}, 4, 4), got {c2w.shape}")
    exposure = np.asarray(exposure)
    if exposure.shape != (v,) or not np.issubdtype(exposure.dtype, np.integer) or (exposure < 0).any():
        raise ValueError(f"exposure must be ({v},) non-negative ints, got {exposure.shape} {exposure.dtype}")
    num_exposures = int(exposure.max()) + 1 if num_exposures is None else int(num_exposures)
    if exposure.max() >= num_exposures:
        raise ValueError(f"exposure ids must be < num_exposures={num_exposures}, got max {exposure.max()}")
    fwd = c2w[:, :2, 2]
    norm = np.linalg.norm(fwd, axis=1)
    if (norm < 1e-6).any():
        raise ValueError(f"cam_to_world: views {np.nonzero(norm < 1e-6)[0].tolist()} look straight up or down")
    f32 = dict(dtype=torch.float32, device=device)
    return ReconViews(
        images=torch.as_tensor(images).to(device), segs=torch.as_tensor(segs).to(device),
        intrinsics=torch.as_tensor(k, **f32), world_to_cam=torch.as_tensor(np.linalg.inv(c2w), **f32),
        exposure=tuple(int(e) for e in exposure), cam_xy=torch.as_tensor(c2w[:, :2, 3], **f32),
        cam_forward=torch.as_tensor(fwd / norm[:, None], **f32), cam_centres=c2w[:, :3, 3].copy(),
        num_exposures=num_exposures,
    )


def view_row(t: torch.Tensor, i: int | torch.Tensor) -> torch.Tensor:
    """Row i of t; i a Python int or a (1,) int64 device tensor (no host sync: CUDA graph capture)."""
    return t[i] if isinstance(i, int) else t.index_select(0, i)[0]


def _box(xy: torch.Tensor, views: ReconViews, i: int | torch.Tensor, ahead: float, behind: float,
         width: float) -> torch.Tensor:
    rel = xy - view_row(views.cam_xy, i)
    f = view_row(views.cam_forward, i)
    along = rel @ f
    across = rel[:, 1] * f[0] - rel[:, 0] * f[1]
    return (along > -behind) & (along < ahead) & (across.abs() < 0.5 * width)


def cull_view(xy: torch.Tensor, views: ReconViews, i: int, ahead: float, behind: float, width: float) -> torch.Tensor:
    """(M,) int64 indices of the surfels (xy (N, 2)) inside view i's ground box. One host sync (nonzero)."""
    return torch.nonzero(_box(xy, views, i, ahead, behind, width)).squeeze(1)


def cull_view_static(xy: torch.Tensor, views: ReconViews, i: int | torch.Tensor, ahead: float, behind: float,
                     width: float, capacity: int) -> tuple[torch.Tensor, torch.Tensor]:
    """cull_view without the host sync: ((capacity,) int64 indices, (capacity,) bool valid).

    i: a view index, or a (1,) int64 device tensor holding one. The first entries are
    cull_view's indices in the same order; the rest are padding
    (valid False; entry k holds surfel k mod N). capacity must be at least the box's surfel
    count (box_capacity), else surfels are silently dropped.

    Padding holds distinct indices, not one repeated index: the gathers' backward on CUDA
    (index_put with accumulate, sort-based) handles the duplicates of an index serially, and
    ~10^4-10^5 padding entries on surfel 0 made the step's backward 248 ms instead of 5 ms on
    an H100 (bench_recon, reference scene). Padded entries get zero opacity (render_inputs) and
    are masked out of the z terms, so their gradients are zero wherever they land.
    """
    idx = torch.nonzero_static(_box(xy, views, i, ahead, behind, width), size=capacity, fill_value=-1).squeeze(1)
    valid = idx >= 0
    pad = torch.arange(capacity, device=idx.device) % xy.shape[0]
    return torch.where(valid, idx, pad), valid


def box_counts(xy: torch.Tensor, views: ReconViews, ahead: float, behind: float, width: float) -> list[int]:
    """The ground-box surfel count of every view (one host sync for all)."""
    return torch.stack([_box(xy, views, i, ahead, behind, width).sum() for i in range(views.num_views)]).tolist()


def box_capacity(xy: torch.Tensor, views: ReconViews, ahead: float, behind: float, width: float,
                 multiple: int = 1024, counts: list[int] | None = None) -> int:
    """The largest ground-box surfel count over all views (xy is fixed), rounded up to `multiple`."""
    most = max(counts if counts is not None else box_counts(xy, views, ahead, behind, width))
    return max(multiple, -(-most // multiple) * multiple)


@dataclass(frozen=True)
class CullTable:
    """Every view's culled surfel indices, computed once (xy is fixed): a step only looks its row up."""

    idx: torch.Tensor  # (V, capacity) int32: view i's cull_view indices (same order), then padding (0)
    counts: torch.Tensor  # (V,) int32 on the device: the number of real entries of each row
    host_counts: tuple[int, ...]  # the same counts on the host

    @property
    def capacity(self) -> int:
        return int(self.idx.shape[1])


def cull_table(xy: torch.Tensor, views: ReconViews, ahead: float, behind: float, width: float,
               max_bytes: int, multiple: int = 1024) -> CullTable | None:
    """The CullTable of these views, or None if it would take more than max_bytes (then cull per step)."""
    counts = box_counts(xy, views, ahead, behind, width)
    capacity = box_capacity(xy, views, ahead, behind, width, multiple, counts)
    if views.num_views * capacity * 4 > max_bytes:
        return None
    idx = torch.empty((views.num_views, capacity), dtype=torch.int32, device=xy.device)
    for i in range(views.num_views):  # cull_view's indices, padded with 0, without a host sync per view
        idx[i] = torch.nonzero_static(_box(xy, views, i, ahead, behind, width), size=capacity, fill_value=0)[:, 0]
    dev_counts = torch.tensor(counts, dtype=torch.int32).to(xy.device)
    return CullTable(idx, dev_counts, tuple(counts))


def lidar_targets(surfel_xy: np.ndarray, points: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """z of the nearest (xy) road LiDAR point of every surfel: ((N,) float32 z, (N,) bool: a point lies
    within max_distance).

    points: (P, 3) world-frame road returns (all frames of all trips of the reconstruction).
    """
    xy = np.asarray(surfel_xy, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (P, 3) world xyz, got {pts.shape}")
    if len(pts) == 0:
        return np.zeros(len(xy), np.float32), np.zeros(len(xy), bool)
    dist, nearest = cKDTree(pts[:, :2]).query(xy, k=1, distance_upper_bound=max_distance)
    found = np.isfinite(dist)
    z = np.zeros(len(xy), np.float32)
    z[found] = pts[nearest[found], 2]
    return z, found
