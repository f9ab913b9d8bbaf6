"""Per-camera training targets at the model's feature stride: PV segmentation and depth.

Frames and pixels (mapping.conventions, mapping.model.view_transform): ego x forward,
y left, z up (origin on the ground); OpenCV camera frame; K maps camera coordinates to
original-image pixels with pixel centres at k + 0.5; img_aug maps original to input
pixels. Feature cell (i, j) at stride s covers input pixels [j s, (j + 1) s) x
[i s, (i + 1) s) of the padded input; the feature grid (h, w) is MapModel.feature_shape.

PV segmentation, channels in MapClass order (divider, ped_crossing, boundary):
- from label images (the paper's choice; the segmenter's output for pseudo-label runs,
  the renderer's true labels for GT runs): lane-marking pixels, crosswalk pixels, and
  outside pixels touching the road surface (3x3 morphological gradient, as the BEV
  post-processing's boundary), max-pooled to the stride. A cell is valid when any of its
  pixels is observed (inside the image and not of the mask class).
- projected (MapTRv2): the target map elements at ground height (z = 0 in the ego
  frame), densified, projected into the input image and drawn 1 cell wide on the
  feature grid; every cell inside the input image is valid.
Depth: LiDAR points (ego frame) projected into the input image; each cell takes the
nearest camera z among its points, as its depth bin (DepthBins.index); -1 = no target.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from mapping.conventions import POLYGON_CLASSES, RoadClass
from mapping.data.records import VectorMap
from mapping.geometry import resample_polyline
from mapping.model.view_transform import DepthBins
from mapping.train.targets import NUM_CLASSES

_NEAR_M = 0.1  # camera z below which projected points are dropped (behind / at the camera)


def _check_hw(feat_hw: tuple[int, int], stride: int, input_hw: tuple[int, int]) -> None:
    h, w = feat_hw
    if h * stride < input_hw[0] or w * stride < input_hw[1]:
        raise ValueError(f"feature grid {feat_hw} at stride {stride} does not cover the input image {input_hw}")


def road_class_channels(road: np.ndarray) -> np.ndarray:
    """(H, W) uint8 RoadClass image -> (3, H, W) bool divider / ped_crossing / boundary pixels."""
    surface = np.isin(road, (RoadClass.ROAD, RoadClass.LANE_MARKING, RoadClass.CROSSWALK)).astype(np.uint8)
    near_surface = cv2.dilate(surface, np.ones((3, 3), np.uint8)) > 0
    boundary = (road == RoadClass.OUTSIDE) & near_surface
    return np.stack([road == RoadClass.LANE_MARKING, road == RoadClass.CROSSWALK, boundary])


def _max_pool(x: np.ndarray, feat_hw: tuple[int, int], stride: int) -> np.ndarray:
    """(..., H, W) bool -> (..., h, w) any over each stride x stride cell (zero padding)."""
    h, w = feat_hw
    pad = [(0, 0)] * (x.ndim - 2) + [(0, h * stride - x.shape[-2]), (0, w * stride - x.shape[-1])]
    x = np.pad(x, pad)
    return x.reshape(*x.shape[:-2], h, stride, w, stride).any(axis=(-3, -1))


def pv_targets_from_labels(road: np.ndarray, feat_hw: tuple[int, int], stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Input-image RoadClass labels (H, W) -> targets (3, h, w) float32 and valid (h, w) bool."""
    if road.ndim != 2 or road.dtype != np.uint8:
        raise ValueError(f"road labels must be an (H, W) uint8 image, got {road.shape} {road.dtype}")
    _check_hw(feat_hw, stride, road.shape)
    targets = _max_pool(road_class_channels(road), feat_hw, stride)
    valid = _max_pool(road != RoadClass.MASK, feat_hw, stride)
    return targets.astype(np.float32), valid


def project_to_input(
    points_ego: np.ndarray, intrinsics: np.ndarray, cam_to_ego: np.ndarray, img_aug: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) ego points -> (P, 2) input-image pixels (u right, v down) and (P,) camera z (metres)."""
    ego_to_cam = np.linalg.inv(cam_to_ego)
    cam = points_ego @ ego_to_cam[:3, :3].T + ego_to_cam[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # points at z = 0: caller drops them
        pix = (cam @ intrinsics.T)[:, :2] / z[:, None]
        pix = pix @ img_aug[:2, :2].T + img_aug[:2, 2]
    return pix, z


def pv_targets_projected(
    vmap: VectorMap,
    intrinsics: np.ndarray,
    cam_to_ego: np.ndarray,
    img_aug: np.ndarray,
    input_hw: tuple[int, int],
    feat_hw: tuple[int, int],
    stride: int,
    densify_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """MapTRv2's PV targets: (3, h, w) float32 lines of the projected map and valid (h, w) bool."""
    _check_hw(feat_hw, stride, input_hw)
    h, w = feat_hw
    out = np.zeros((NUM_CLASSES, h, w), np.uint8)
    shift = 4  # cv2 sub-pixel bits
    for e in vmap.elements:
        closed = int(e.cls) in POLYGON_CLASSES
        length = float(np.linalg.norm(np.diff(e.points, axis=0), axis=1).sum())
        pts = resample_polyline(e.points, max(2, int(np.ceil(length / densify_m)) + 1), closed=closed)
        pix, z = project_to_input(np.c_[pts, np.zeros(len(pts))], intrinsics, cam_to_ego, img_aug)
        front = z > _NEAR_M
        # runs of consecutive points in front of the camera, each drawn as one polyline
        edges = np.flatnonzero(np.diff(np.r_[0, front.astype(np.int8), 0]))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a < 2:
                continue
            # feature-grid coordinates with integer cell centres for cv2
            xy = np.round((pix[a:b] / stride - 0.5) * (1 << shift))
            xy = np.clip(xy, -(1 << 24), 1 << 24).astype(np.int32)  # far off-image points stay drawable
            cv2.polylines(out[int(e.cls)], [xy], False, 1, thickness=1, lineType=cv2.LINE_8, shift=shift)
    valid = np.zeros((h, w), bool)
    valid[: -(-input_hw[0] // stride), : -(-input_hw[1] // stride)] = True
    return out.astype(np.float32), valid


def depth_targets(
    points_ego: np.ndarray,
    intrinsics: np.ndarray,
    cam_to_ego: np.ndarray,
    img_aug: np.ndarray,
    input_hw: tuple[int, int],
    feat_hw: tuple[int, int],
    stride: int,
    bins: DepthBins,
) -> np.ndarray:
    """(h, w) int64 depth bin of the nearest LiDAR point per feature cell; -1 where none (or out of bins)."""
    _check_hw(feat_hw, stride, input_hw)
    h, w = feat_hw
    if points_ego.ndim != 2 or points_ego.shape[1] < 3:
        raise ValueError(f"LiDAR points must be (P, >=3) ego xyz..., got {points_ego.shape}")
    pix, z = project_to_input(points_ego[:, :3].astype(np.float64), intrinsics, cam_to_ego, img_aug)
    ok = (z > _NEAR_M) & np.isfinite(pix).all(1)
    ok &= (pix[:, 0] >= 0) & (pix[:, 0] < input_hw[1]) & (pix[:, 1] >= 0) & (pix[:, 1] < input_hw[0])
    cell = (pix[ok, 1] // stride).astype(np.int64) * w + (pix[ok, 0] // stride).astype(np.int64)
    nearest = np.full(h * w, np.inf)
    np.minimum.at(nearest, cell, z[ok])
    return bins.index(torch.from_numpy(nearest.reshape(h, w))).numpy()
