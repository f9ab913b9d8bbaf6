"""Image augmentation of one camera image, with the pixel map it applies (img_aug).

Pixel coordinates are continuous with pixel centres at k + 0.5 (mapping.conventions);
img_aug (3, 3) maps original-image pixels to input-image pixels, as MapModel expects.
Geometric part (BEVDet-style, MapTR uses the fixed rescale only): resize by
scale = image_scale x U[1 - r, 1 + r], then crop (or zero-pad) to the fixed output
size round(image_scale x original) with a random offset, so every camera and sample
keeps one input size. Photometric part: mmdet's PhotoMetricDistortion as MapTR applies
it (brightness, contrast before or after saturation / hue, each with probability p).

Label images go through `warp_labels` with the same img_aug (nearest neighbour; pixels
from outside the original image get `fill`). The photometric part is a draw (Photometric,
from the sample's generator) and its application: apply_photometric on the host, or
apply_photometric_torch for a batch on the device (the device data path).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
import torch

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


@dataclass(frozen=True)
class Photometric:
    """One draw of mmdet's PhotoMetricDistortion (None: that step is skipped)."""

    brightness: float | None  # added to 0..255 intensities
    contrast: float | None  # intensity factor
    contrast_first: bool  # contrast before (True) or after the saturation / hue steps
    saturation: float | None  # HSV saturation factor
    hue: float | None  # added to HSV hue, degrees

    def as_row(self) -> list[float]:
        """[brightness, contrast, contrast_first, saturation, hue] with NaN for a skipped step (the device twin's input)."""
        nan = float("nan")
        pick = lambda v: nan if v is None else float(v)  # noqa: E731
        return [pick(self.brightness), pick(self.contrast), float(self.contrast_first), pick(self.saturation),
                pick(self.hue)]  # fmt: skip


def draw_photometric(cfg: AugmentConfig, rng: np.random.Generator) -> Photometric:
    """The random choices of one image's photometric augmentation, in the order photometric has always drawn them."""
    p = cfg.photometric_prob
    brightness = rng.uniform(-cfg.brightness_delta, cfg.brightness_delta) if rng.random() < p else None
    contrast_first = bool(rng.random() < 0.5)
    contrast = rng.uniform(*cfg.contrast_range) if rng.random() < p else None
    do_sat, do_hue = rng.random() < p, rng.random() < p
    saturation = rng.uniform(*cfg.saturation_range) if do_sat else None
    hue = rng.uniform(-cfg.hue_delta, cfg.hue_delta) if do_hue else None
    return Photometric(brightness, contrast, contrast_first, saturation, hue)


def apply_photometric(image: np.ndarray, draw: Photometric) -> np.ndarray:
    """The photometric augmentation `draw` of an RGB uint8 image (OpenCV's float HSV); returns uint8."""
    img = image.astype(np.float32)
    if draw.brightness is not None:
        img += draw.brightness
    if draw.contrast_first and draw.contrast is not None:
        img *= draw.contrast
    if draw.saturation is not None or draw.hue is not None:
        hsv = cv2.cvtColor(np.clip(img, 0, 255).astype(np.float32) / 255.0, cv2.COLOR_RGB2HSV)  # H in degrees
        if draw.saturation is not None:
            hsv[..., 1] = np.clip(hsv[..., 1] * draw.saturation, 0.0, 1.0)
        if draw.hue is not None:
            hsv[..., 0] = (hsv[..., 0] + draw.hue) % 360.0
        img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255.0
    if not draw.contrast_first and draw.contrast is not None:
        img *= draw.contrast
    return np.clip(img, 0, 255).astype(np.uint8)


def photometric(image: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """mmdet PhotoMetricDistortion on an RGB uint8 image; returns uint8."""
    return apply_photometric(image, draw_photometric(cfg, rng))


_F32 = torch.float32


def _rgb_to_hsv(rgb: torch.Tensor) -> torch.Tensor:
    """(..., 3) float RGB in [0, 1] -> (..., 3) HSV with H in degrees, as OpenCV's float RGB2HSV."""
    r, g, b = rgb.unbind(-1)
    v = torch.maximum(torch.maximum(r, g), b)
    diff = v - torch.minimum(torch.minimum(r, g), b)
    eps = float(np.finfo(np.float32).eps)  # FLT_EPSILON; Python scalars: no host-to-device copies
    s = diff / (v.abs() + eps)
    k = 60.0 / (diff + eps)
    h = torch.where(v == r, (g - b) * k, torch.where(v == g, (b - r) * k + 120.0, (r - g) * k + 240.0))
    return torch.stack([torch.where(h < 0, h + 360.0, h), s, v], -1)


@functools.cache
def _sectors(device: torch.device) -> torch.Tensor:
    """OpenCV's HSV2RGB sector table (b, g, r tab indices per sector), reversed to (r, g, b), once per device."""
    return torch.tensor([[1, 3, 0], [1, 0, 2], [3, 0, 1], [0, 2, 1], [0, 1, 3], [2, 1, 0]], device=device).flip(-1)


def _hsv_to_rgb(hsv: torch.Tensor) -> torch.Tensor:
    """(..., 3) HSV (H degrees) -> RGB in [0, 1], as OpenCV's float HSV2RGB."""
    h, s, v = hsv.unbind(-1)
    h6 = h * float(np.float32(6.0) / np.float32(360.0))  # OpenCV's float hscale
    h6 = torch.remainder(h6, 6.0)
    sector = torch.floor(h6)
    f = h6 - sector
    sector = sector.long().clamp(0, 5)
    tab = torch.stack([v, v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))], -1)
    # OpenCV's sector table gives (b, g, r) tab indices; RGB output takes them as (r, g, b) = [2], [1], [0]
    idx = _sectors(hsv.device)[sector]  # (..., 3) r, g, b
    rgb = torch.gather(tab, -1, idx)
    return torch.where((s == 0)[..., None], v[..., None].expand_as(rgb), rgb)


def apply_photometric_torch(images: torch.Tensor, draws: torch.Tensor) -> torch.Tensor:
    """The twin of apply_photometric on the device: images (M, H, W, 3) uint8, draws (M, 5) Photometric.as_row
    rows -> (M, H, W, 3) uint8. Float32 in the same order of operations as the numpy path; equal up to
    float rounding in the HSV conversion (a pixel may differ by 1 after the truncation to uint8)."""
    img = images.to(_F32)
    d = draws.to(device=images.device, dtype=_F32)[:, None, None, :]
    bright, alpha, first, sat, hue = d.unbind(-1)
    img = torch.where(torch.isnan(bright)[..., None], img, img + bright[..., None])
    before = (first > 0.5) & ~torch.isnan(alpha)
    img = torch.where(before[..., None], img * alpha[..., None], img)
    do_hsv = ~torch.isnan(sat) | ~torch.isnan(hue)
    if images.device.type != "cpu" or bool(do_hsv.any()):  # on a GPU always (no host sync); on a CPU when needed
        hsv = _rgb_to_hsv(img.clamp(0, 255) / 255.0)
        hh, ss, vv = hsv.unbind(-1)
        ss = torch.where(torch.isnan(sat), ss, (ss * sat).clamp(0.0, 1.0))
        hh = torch.where(torch.isnan(hue), hh, torch.remainder(hh + hue, 360.0))
        rgb = _hsv_to_rgb(torch.stack([hh, ss, vv], -1)) * 255.0
        img = torch.where(do_hsv[..., None], rgb, img)
    after = (first <= 0.5) & ~torch.isnan(alpha)
    img = torch.where(after[..., None], img * alpha[..., None], img)
    return img.clamp(0, 255).to(torch.uint8)
