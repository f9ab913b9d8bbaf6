"""Scores of BEV reconstructions against the synthetic world's truth.

For each keyframe, the truth is taken at its true pose (Frame.ego_to_world_true, planar):
the 6-class BEV raster (mapping.data.synthetic.world_bev_labels) and the ground height
(engine.sim.scene.ground_height_at) at the world xy of every BEV cell centre. The render
was made at the recorded pose; a cell of the render and of the truth are the same ego
cell, so trip misalignment shows up as error, as it would in the pseudo-labels.

Only the unpadded BEV range counts. Class IoU per road class c in 1..5 is computed on
the observed area: |pred = c and true = c| / |pred = c or true = c| over observed
pixels, pooled over keyframes (true MASK pixels, e.g. building footprints, count
against the predicted class). Chance IoU for class c of frequency p (over observed
pixels) is p / (2 - p): a prediction drawn independently with the true frequencies.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from engine.recon.field import nearest_pose_plane_z
from engine.sim.scene import ground_height_at
from mapping.conventions import ROAD_CLASS_NAMES, BevGrid, RoadClass
from mapping.data.store import WorldStore
from mapping.data.synthetic.gt import planar_pose, world_bev_labels
from mapping.labels.reconstruct import with_poses
from mapping.labels.records import GroupResult

CLASSES = tuple(int(c) for c in RoadClass if c != RoadClass.MASK)


@dataclass
class ReconScores:
    """Pooled counts over keyframes; `summary()` turns them into metrics."""

    inter: np.ndarray = field(default_factory=lambda: np.zeros(len(ROAD_CLASS_NAMES), np.int64))
    union: np.ndarray = field(default_factory=lambda: np.zeros(len(ROAD_CLASS_NAMES), np.int64))
    true_count: np.ndarray = field(default_factory=lambda: np.zeros(len(ROAD_CLASS_NAMES), np.int64))
    correct: int = 0
    observed: int = 0
    pixels: int = 0
    coverage: list[float] = field(default_factory=list)
    z_err: list[np.ndarray] = field(default_factory=list)
    z_err_init: list[np.ndarray] = field(default_factory=list)

    def add(self, classes: np.ndarray, observed: np.ndarray, truth: np.ndarray, z_err: np.ndarray | None = None,
            z_err_init: np.ndarray | None = None) -> None:
        """One keyframe over the unpadded range: predicted classes, observed mask, true classes, and the
        z errors of the observed cells (current surface and initial surface)."""
        if not classes.shape == observed.shape == truth.shape:
            raise ValueError(f"classes {classes.shape}, observed {observed.shape}, truth {truth.shape} must match")
        p, t = classes[observed], truth[observed]
        for c in CLASSES:
            pc, tc = p == c, t == c
            self.inter[c] += int((pc & tc).sum())
            self.union[c] += int((pc | tc).sum())
            self.true_count[c] += int(tc.sum())
        self.correct += int((p == t).sum())
        self.observed += int(observed.sum())
        self.pixels += observed.size
        self.coverage.append(float(observed.mean()))
        if z_err is not None:
            self.z_err.append(np.asarray(z_err, np.float64).ravel())
        if z_err_init is not None:
            self.z_err_init.append(np.asarray(z_err_init, np.float64).ravel())

    def merge(self, other: "ReconScores") -> None:
        for name in ("inter", "union", "true_count"):
            getattr(self, name)[:] += getattr(other, name)
        self.correct += other.correct
        self.observed += other.observed
        self.pixels += other.pixels
        self.coverage += other.coverage
        self.z_err += other.z_err
        self.z_err_init += other.z_err_init

    def summary(self) -> dict:
        obs = max(self.observed, 1)
        iou = {ROAD_CLASS_NAMES[c]: float(self.inter[c] / self.union[c]) if self.union[c] else float("nan")
               for c in CLASSES}
        freq = self.true_count / obs
        chance = {ROAD_CLASS_NAMES[c]: float(freq[c] / (2 - freq[c])) for c in CLASSES}
        present = [ROAD_CLASS_NAMES[c] for c in CLASSES if self.true_count[c] > 0]
        out = {"iou": iou, "chance_iou": chance,
               "miou": float(np.mean([iou[n] for n in present])) if present else float("nan"),
               "chance_miou": float(np.mean([chance[n] for n in present])) if present else float("nan"),
               "pixel_accuracy": self.correct / obs,
               "coverage_mean": float(np.mean(self.coverage)) if self.coverage else 0.0,
               "observed_fraction": self.observed / max(self.pixels, 1), "keyframes": len(self.coverage)}
        for name, errs in (("z", self.z_err), ("z_init", self.z_err_init)):
            e = np.concatenate(errs) if errs else np.zeros(0)
            e = e[np.isfinite(e)]
            if len(e):
                a = np.abs(e)
                out[name] = {"mean_abs_m": float(a.mean()), "rmse_m": float(np.sqrt((e**2).mean())),
                             "median_abs_m": float(np.median(a)), "p95_abs_m": float(np.percentile(a, 95)),
                             "bias_m": float(e.mean()), "cells": int(len(e))}
        return out


def true_bev(location, ego_to_world_true: np.ndarray, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """((H, W) uint8 true road classes, (H, W) float64 true ground height) over grid at the true planar pose."""
    labels = world_bev_labels(location, ego_to_world_true, grid)
    p = planar_pose(ego_to_world_true)
    wxy = grid.cell_centres_xy() @ p[:2, :2].T + p[:2, 2]
    return labels, ground_height_at(location.ground, wxy)


def crop(a: np.ndarray, pad_px: int) -> np.ndarray:
    """The unpadded range of a raster over grid.padded(pad_px)."""
    return a[pad_px : a.shape[0] - pad_px, pad_px : a.shape[1] - pad_px] if pad_px else a


def score_group(store: WorldStore, result: GroupResult, location, scores: ReconScores | None = None) -> ReconScores:
    """Add every keyframe of a finished group to `scores` (new if None); location: its LocationScene.

    z_init is the error of the initial surface (each cell on its nearest recorded pose's
    ground plane, as engine.recon.field initialises the surfels) on the same cells.
    """
    scores = ReconScores() if scores is None else scores
    g = result.render.settings.grid
    grid, pad = g.grid(), g.pad_px
    padded = grid.padded(pad)
    true_poses = result.field.poses == "true"
    trips = {t: with_poses(store.trip(result.field.location, t), true_poses) for t in result.field.trips}
    poses = np.concatenate([np.stack([f.ego_to_world for f in t.frames]) for t in trips.values()])
    cells = crop(padded.cell_centres_xy(), pad)
    for token, entry in result.keyframes.items():
        frame = next(f for f in trips[entry.trip].frames if f.token == token)
        if frame.ego_to_world_true is None:
            raise ValueError(f"{result.root}: keyframe {token} has no true pose; scores need a synthetic world")
        bev = result.bev(token)
        labels, z_true = true_bev(location, frame.ego_to_world_true, grid)
        obs = crop(bev.observed, pad)
        rec = planar_pose(frame.ego_to_world)
        z0, _ = nearest_pose_plane_z(poses, cells[obs] @ rec[:2, :2].T + rec[:2, 2])
        scores.add(crop(bev.classes, pad), obs, labels, crop(bev.height, pad)[obs] - z_true[obs],
                   z0 - z_true[obs])
    return scores


def score_results(store: WorldStore, results: list[GroupResult], build_location) -> dict:
    """Scores of finished groups, per group and pooled per split:
    {"groups": {name: summary + stats + trips}, "splits": {split: summary}}.

    build_location: location name -> its LocationScene (built once per location here).
    """
    scenes, per_split, groups = {}, {}, {}
    split_of = {loc.name: loc.split for loc in store.locations()}
    for res in results:
        loc = res.field.location
        if loc not in scenes:
            scenes[loc] = build_location(loc)
        mine = score_group(store, res, scenes[loc])
        per_split.setdefault(split_of[loc], ReconScores()).merge(mine)
        stats = {**res.field.stats.to_json(), "bev_seconds": res.render.stats.bev_seconds,
                 "bev_per_keyframe_s": res.render.stats.bev_per_keyframe_s}
        groups[res.group] = {**mine.summary(), "stats": stats, "trips": list(res.field.trips)}
    return {"groups": groups, "splits": {s: sc.summary() for s, sc in per_split.items()}}
