"""Image augmentation of one camera image, with the pixel map it applies (img_aug).

Pixel coordinates are continuous with pixel centres at k + 0.5 (mapping.conventions);
img_aug (3, 3) maps original-image pixels to input-image pixels, as MapModel expects.
Geometric part (BEVDet-style, MapTR uses the fixed rescale only): resize by
scale = image_scale x U[1 - r, 1 + r], then crop (or zero-pad) to the fixed output
size round(image_scale x original) with a random offset, so every camera and sample
keeps one input size. Photometric part: mmdet's PhotoMetricDistortion as MapTR applies
it (brightness, contrast before or after saturation / hue, each with probability p).

Label images go through `warp_labels` with the same img_aug (nearest neighbour; pixels
from outside the original image get `fill`).
"""

from __future__ import annotations

import cv2
import numpy as np

from mapping.train.config import AugmentConfig


def output_size(width: int, height: int, image_scale: float) -> tuple[int, int]:
    """(W, H) of the model input for a stored image of width x height."""
    return max(1, int(round(width * image_scale))), max(1, int(round(height * image_scale)))


def _cv2_matrix(img_aug: np.ndarray) -> np.ndarray:
    """img_aug in continuous pixels -> the 2x3 matrix cv2.warpAffine uses (integer pixel centres)."""
    shift = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    return (np.linalg.inv(shift) @ img_aug @ shift)[:2]


def geometric_aug(
    width: int, height: int, image_scale: float, cfg: AugmentConfig | None, rng: np.random.Generator | None
) -> tuple[np.ndarray, tuple[int, int]]:
    """img_aug (3, 3) float64 and the output (W, H) for one image."""
    out_w, out_h = output_size(width, height, image_scale)
    jitter = cfg.resize_jitter if (cfg is not None and cfg.enabled and rng is not None) else 0.0
    if jitter == 0.0:
        # exact per-axis scales: the output grid covers the original image edge to edge
        return np.diag([out_w / width, out_h / height, 1.0]), (out_w, out_h)
    s = image_scale * rng.uniform(1.0 - jitter, 1.0 + jitter)
    rw, rh = width * s, height * s
    # crop offsets: anywhere when the resized image is larger, centred padding range otherwise
    ox = rng.uniform(min(0.0, rw - out_w), max(0.0, rw - out_w))
    oy = rng.uniform(min(0.0, rh - out_h), max(0.0, rh - out_h))
    return np.array([[s, 0.0, -ox], [0.0, s, -oy], [0.0, 0.0, 1.0]]), (out_w, out_h)


def warp_image(image: np.ndarray, img_aug: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """RGB uint8 (H, W, 3) -> (size[1], size[0], 3) under img_aug (area filter when shrinking)."""
    if np.allclose(img_aug[:2, 2], 0.0) and np.isclose(img_aug[0, 1], 0) and np.isclose(img_aug[1, 0], 0):
        h, w = image.shape[:2]
        if np.isclose(img_aug[0, 0], size[0] / w) and np.isclose(img_aug[1, 1], size[1] / h):
            shrink = size[0] < w
            return cv2.resize(image, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return cv2.warpAffine(image, _cv2_matrix(img_aug), size, flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))


def warp_labels(labels: np.ndarray, img_aug: np.ndarray, size: tuple[int, int], fill: int) -> np.ndarray:
    """(H, W) uint8 label image -> (size[1], size[0]) under img_aug, nearest neighbour."""
    return cv2.warpAffine(labels, _cv2_matrix(img_aug), size, flags=cv2.INTER_NEAREST, borderValue=int(fill))


def photometric(image: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """mmdet PhotoMetricDistortion on an RGB uint8 image; returns uint8."""
    p = cfg.photometric_prob
    img = image.astype(np.float32)
    if rng.random() < p:
        img += rng.uniform(-cfg.brightness_delta, cfg.brightness_delta)
    contrast_first = rng.random() < 0.5
    alpha = rng.uniform(*cfg.contrast_range) if rng.random() < p else None
    if contrast_first and alpha is not None:
        img *= alpha
    do_sat, do_hue = rng.random() < p, rng.random() < p
    if do_sat or do_hue:
        hsv = cv2.cvtColor(np.clip(img, 0, 255).astype(np.float32) / 255.0, cv2.COLOR_RGB2HSV)  # H in degrees
        if do_sat:
            hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(*cfg.saturation_range), 0.0, 1.0)
        if do_hue:
            hsv[..., 0] = (hsv[..., 0] + rng.uniform(-cfg.hue_delta, cfg.hue_delta)) % 360.0
        img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255.0
    if not contrast_first and alpha is not None:
        img *= alpha
    return np.clip(img, 0, 255).astype(np.uint8)
