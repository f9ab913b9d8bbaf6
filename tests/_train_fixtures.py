"""A tiny world folder in the store format (mapping.data.store), written without the simulator.

Two locations (train / val), one trip each, a few keyframes; two cameras (front, rear)
at 1.6 m height with small random images, fine label images, LiDAR points on the
ground; a GT map of two dividers, a boundary and a ped crossing per keyframe, in the
ego frame. Also a pseudo-label store over the train keyframes with known coverage.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from mapping.conventions import MapClass, pseudo_label_grid
from mapping.data.io import atomic_write_json, write_array, write_image
from mapping.data.records import Camera, Frame, MapElement, Trip, VectorMap
from mapping.data.store import FORMAT_VERSION, vector_map_to_json, write_trip_json
from mapping.labels.post import PseudoLabel
from mapping.labels.store import write_label_store
from mapping.semantics.taxonomy import fine_id

CAM_HW = (32, 64)
ROAD, LANE, CROSS, SIDEWALK = (fine_id(n) for n in ("road", "marking--continuous--solid", "crosswalk-plain", "sidewalk"))


def camera(name: str, yaw: float, hw: tuple[int, int] = CAM_HW) -> Camera:
    """A level pinhole camera 1.6 m above the ego origin looking along yaw (0 = forward)."""
    h, w = hw
    k = np.array([[0.5 * w, 0.0, w / 2], [0.0, 0.5 * w, h / 2], [0.0, 0.0, 1.0]])
    c, s = math.cos(yaw), math.sin(yaw)
    t = np.eye(4)
    # OpenCV axes (x right, y down, z forward) as ego vectors
    t[:3, :3] = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
    t[:3, 3] = [c, s, 1.6]
    return Camera(name, k, t, w, h)


def gt_map(shift: float) -> VectorMap:
    xs = np.linspace(-25.0, 25.0, 6)
    return VectorMap(
        (
            MapElement(MapClass.DIVIDER, np.c_[xs, np.full(6, 1.75 + shift)]),
            MapElement(MapClass.DIVIDER, np.c_[xs, np.full(6, -1.75 + shift)]),
            MapElement(MapClass.BOUNDARY, np.c_[xs, np.full(6, -6.0 + shift)]),
            MapElement(MapClass.PED_CROSSING, np.array([[8.0, -5.0], [12.0, -5.0], [12.0, 5.0], [8.0, 5.0], [8.0, -5.0]])),
        )
    )


def label_image(rng: np.random.Generator, hw: tuple[int, int]) -> np.ndarray:
    h, w = hw
    img = np.full(hw, fine_id("sky"), np.uint8)
    img[h // 2 :] = ROAD
    img[h // 2 :, : w // 8] = SIDEWALK
    img[3 * h // 4 :, w // 2 : w // 2 + 2] = LANE
    img[h - 4 :, w // 4 : w // 4 + 6] = CROSS
    return img


def write_tiny_world(root: Path, keyframes: int = 4, val_keyframes: int = 2, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    cams = (camera("CAM_FRONT", 0.0), camera("CAM_BACK", math.pi))
    locations = []
    for loc_i, (split, n) in enumerate((("train", keyframes), ("val", val_keyframes))):
        loc, trip_token = f"loc{loc_i}", f"trip{loc_i}"
        trip_dir = root / loc / trip_token
        frames, gt = [], {}
        for f_i in range(n):
            token = f"{trip_token}_kf{f_i}"
            pose = np.eye(4)
            pose[0, 3] = 5.0 * f_i
            images, labels = {}, {}
            for cam in cams:
                write_image(trip_dir / cam.name / f"{token}.png", rng.integers(0, 256, (*CAM_HW, 3), dtype=np.uint8))
                write_image(trip_dir / cam.name / f"{token}_label.png", label_image(rng, CAM_HW))
                images[cam.name], labels[cam.name] = f"{cam.name}/{token}.png", f"{cam.name}/{token}_label.png"
            pts = np.c_[rng.uniform(-20, 20, (200, 2)), np.zeros(200), np.ones(200), np.ones(200)].astype(np.float32)
            write_array(trip_dir / "LIDAR" / f"{token}.npy", pts)
            frames.append(Frame(token, 0.5 * f_i, pose, images, labels, {}, f"LIDAR/{token}.npy", True))
            gt[token] = vector_map_to_json(gt_map(0.2 * f_i))
        write_trip_json(trip_dir, Trip(trip_token, loc, cams, tuple(frames)))
        atomic_write_json(trip_dir / "gt.json", gt)
        atomic_write_json(root / loc / "map.json", {"elements": []})
        locations.append({"name": loc, "trips": [trip_token], "split": split})
    atomic_write_json(root / "world.json", {"version": FORMAT_VERSION, "locations": locations})
    return root


def observed_mask(fraction: float) -> np.ndarray:
    """A pseudo-label mask observing the front `fraction` of the BEV range (rows from the top)."""
    grid = pseudo_label_grid()
    mask = np.zeros(grid.shape, bool)
    mask[: int(round(fraction * grid.height))] = True
    return mask


def write_tiny_labels(root: Path, tokens: list[str], fractions: list[float]) -> Path:
    """A label store whose label of tokens[i] observes the front fractions[i] of the range."""
    labels = {}
    for i, (token, frac) in enumerate(zip(tokens, fractions)):
        mask = observed_mask(frac)
        vmap = VectorMap(tuple(e for e in gt_map(0.1 * i).elements if e.points[:, 0].max() > 30 * (1 - 2 * frac)))
        labels[token] = PseudoLabel(vmap, mask, float(mask.mean()))
    write_label_store(root, "testhash", labels)
    return root
