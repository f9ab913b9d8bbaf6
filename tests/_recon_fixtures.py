"""A tiny synthetic road for reconstruction tests, rendered with the surfel renderer itself.

Ground: a GroundSurface (engine.sim.scene) with a smooth random albedo and a height grid
z = 0.15 sin(x / 3) + 0.03 y (so ground_height_at is the truth); road classes: road for
|y| < 3 m with a dashed lane marking at y = 1.5 m, outside beyond. Truth images come from
a fine (5 cm) surfel field on that ground; the rig drives 5 m along x with four 64 x 32
cameras (front, back, two sides) pitched 0.25 rad down, 1.5 m above the ego origin (z = 0:
the initial surfel plane is flat, 0.11 m mean error from the truth).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from engine.kernels.surfel_raster import PerspectiveCameras, render_surfels
from engine.recon.views import ReconViews, make_views
from engine.sim.scene import GroundSurface, ground_height_at

W, H = 64, 32
K = np.array([[40.0, 0.0, W / 2], [0.0, 40.0, H / 2], [0.0, 0.0, 1.0]])
YAWS = (0.0, np.pi, 1.2, -1.2)


@dataclass(frozen=True)
class SynthRoad:
    ground: GroundSurface
    poses: np.ndarray  # (P, 4, 4) ego poses
    views: ReconViews


def _ground(rng: np.random.Generator) -> GroundSurface:
    n, res, origin = 240, 0.1, np.array([-12.0, -12.0])
    blobs = cv2.GaussianBlur(rng.random((n, n, 3)).astype(np.float32), (0, 0), 2.0)
    blobs = (blobs - blobs.min()) / (blobs.max() - blobs.min())
    hx = np.arange(49) * 0.5 + origin[0]
    x, y = np.meshgrid(hx, hx)
    height = (0.15 * np.sin(x / 3.0) + 0.03 * y).astype(np.float32)
    return GroundSurface(origin, res, np.zeros((n, n), np.uint8), (40 + 180 * blobs).astype(np.uint8), 0.5, height)


def road_class(xy: np.ndarray) -> np.ndarray:
    x, y = xy[..., 0], xy[..., 1]
    cls = np.where(np.abs(y) < 3.0, 3, 4)
    return np.where((np.abs(y - 1.5) < 0.15) & (np.mod(x, 2.0) < 1.0), 1, cls)


def albedo_at(ground: GroundSurface, xy: np.ndarray) -> np.ndarray:
    ix = ((xy - ground.origin) / ground.resolution).astype(int)
    return ground.albedo[ix[:, 1], ix[:, 0]] / 255.0


def cam_to_ego(yaw: float, pitch: float = 0.25, height: float = 1.5) -> np.ndarray:
    f = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
    r = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = r, np.cross(f, r), f, (0.0, 0.0, height)
    return m


def synth_road(seed: int = 0, frames: int = 6) -> SynthRoad:
    rng = np.random.default_rng(seed)
    ground = _ground(rng)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, 0, 3] = np.linspace(-2.0, 3.0, frames)
    s = 0.05
    gx, gy = np.meshgrid(np.arange(-12, 12, s) + s / 2, np.arange(-6, 6, s) + s / 2)
    xy = np.stack([gx.ravel(), gy.ravel()], 1)
    n = len(xy)
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    truth = (t(np.concatenate([xy, ground_height_at(ground, xy)[:, None]], 1)), t(np.tile([1.0, 0, 0, 0], (n, 1))),
             t(np.full((n, 2), 0.6 * s)), t(np.full(n, 0.99)),
             t(np.concatenate([albedo_at(ground, xy), np.eye(6)[road_class(xy)]], 1)))
    images, segs, c2ws, exposure = [], [], [], []
    for p in poses:
        for ci, yaw in enumerate(YAWS):
            c2w = p @ cam_to_ego(yaw)
            cam = PerspectiveCameras.from_cam_to_world(K[None], c2w[None], W, H, near=0.1, far=60.0)
            out = render_surfels(*truth, cam)
            images.append((out.features[0, ..., :3].clamp(0, 1).numpy() * 255).round().astype(np.uint8))
            cls = out.features[0, ..., 3:].argmax(-1).numpy()
            segs.append(np.where(out.alpha[0].numpy() > 0.5, cls, 0).astype(np.uint8))
            c2ws.append(c2w)
            exposure.append(ci)
    ks = np.tile(K, (len(images), 1, 1))
    views = make_views(np.stack(images), np.stack(segs), ks, np.stack(c2ws), np.array(exposure))
    return SynthRoad(ground, poses, views)


def lidar_points(ground: GroundSurface, rng: np.random.Generator, n: int = 4000, noise: float = 0.01) -> np.ndarray:
    """(n, 3) returns on the true ground within the rig's reach, with range-like noise on z."""
    xy = rng.uniform([-8.0, -5.0], [9.0, 5.0], size=(n, 2))
    return np.concatenate([xy, (ground_height_at(ground, xy) + rng.normal(0, noise, n))[:, None]], 1)
