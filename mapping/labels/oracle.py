"""Oracle pseudo-labels: the post-processing applied to the synthetic world's true BEV.

The upper bound of the label pipeline (the "upper bound" row of the paper's Tab. 1):
with segmentation, reconstruction and poses perfect, what the post-processing and
vectorisation alone lose. Per keyframe, mapping.data.synthetic.world_bev_labels
rasterises the true road classes (nearest texel of the location's label raster) at the
keyframe's true pose, on the padded pseudo-label grid (BEV range at 20 px/m, padded by
PSEUDO_LABEL_PAD_PX), and mapping.labels.post.postprocess vectorises it. The GT is
gt_in_ego at the same true pose, as the simulator stores it, so both share one planar
ego frame (x forward, y left, metres). Off the world and under buildings the true BEV
is MASK; that is the oracle's unobserved area.

No simulation is needed: keyframes come from build_location + plan_trips, tokens are
the simulator's (TripPlan.frame_token), so results pair with a simulated store's GT.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Optional

import numpy as np

from mapping.conventions import PSEUDO_LABEL_PAD_PX, BevGrid, pseudo_label_grid
from mapping.data.records import VectorMap
from mapping.data.synthetic import LocationScene, WorldConfig, build_location, gt_in_ego, plan_trips, world_bev_labels
from mapping.eval.chamfer_ap import ChamferApResult, ScoredElement, evaluate_chamfer_ap, markdown_table
from mapping.geometry import BevMask
from mapping.labels.post import PostConfig, PseudoLabel, StepTimes, postprocess

SPLITS = ("all", "train", "val")


@dataclass(frozen=True)
class OracleRunConfig:
    """Options of scripts/eval_oracle_post.py (key `oracle`, given as +oracle.every=3 etc.)."""

    split: str = "all"  # all / train / val
    every: int = 1  # every n-th keyframe
    out: Optional[str] = None  # output path without extension (.json, .md); None: Hydra's run dir
    cv2_threads: int = 1  # label generation runs one keyframe per worker process

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise ValueError(f"oracle.split must be one of {SPLITS}, got {self.split!r}")
        if self.every < 1:
            raise ValueError(f"oracle.every must be >= 1, got {self.every}")
        if self.cv2_threads < 0:
            raise ValueError(f"oracle.cv2_threads must be >= 0, got {self.cv2_threads}")


def oracle_class_map(
    location: LocationScene, ego_to_world: np.ndarray, grid: BevGrid | None = None, pad_px: int = PSEUDO_LABEL_PAD_PX
) -> np.ndarray:
    """(H + 2 pad, W + 2 pad) uint8 true RoadClass map of the padded grid at the pose (4, 4).

    grid is the unpadded BEV grid (default: the pseudo-label grid, 20 px/m)."""
    grid = grid or pseudo_label_grid()
    if pad_px < 0:
        raise ValueError(f"pad_px must be >= 0, got {pad_px}")
    return world_bev_labels(location, ego_to_world, grid.padded(pad_px))


def oracle_label(
    location: LocationScene,
    ego_to_world: np.ndarray,
    cfg: PostConfig | None = None,
    grid: BevGrid | None = None,
    pad_px: int = PSEUDO_LABEL_PAD_PX,
    times: StepTimes | None = None,
) -> PseudoLabel:
    """The pseudo-label that perfect semantics, geometry and poses would give at this pose.

    ego_to_world is the keyframe's true pose (TripPlan.ego_to_world_true[i]); cfg the
    post-processing (default PostConfig()); times, if given, receives the step seconds.
    """
    grid = grid or pseudo_label_grid()
    class_map = oracle_class_map(location, ego_to_world, grid, pad_px)
    return postprocess(class_map, None, cfg, grid, pad_px, times)


@dataclass(frozen=True)
class OracleKeyframe:
    """A keyframe of the synthetic world, as the simulator would store it."""

    token: str  # TripPlan.frame_token: "<location>-trip<k>-f<i>"
    location: str  # LocationScene.name
    split: str  # train / val (geographic)
    ego_to_world: np.ndarray  # (4, 4) true pose: the GT's and the oracle BEV's ego frame


def world_keyframes(
    world: WorldConfig, split: str = "all", every: int = 1
) -> Iterator[tuple[LocationScene, OracleKeyframe]]:
    """Every `every`-th keyframe (in location, trip, frame order) of the world's `split`
    (all / train / val), with its location. Locations are built one at a time."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    k = 0
    for index in range(world.locations.count):
        location = build_location(world, index)
        if split != "all" and location.split != split:
            continue
        for plan in plan_trips(world, location):
            for i in np.flatnonzero(plan.is_keyframe):
                if k % every == 0:
                    pose = plan.ego_to_world_true[i]
                    yield location, OracleKeyframe(plan.frame_token(int(i)), location.name, location.split, pose)
                k += 1


@dataclass(frozen=True)
class OracleEvaluation:
    """Chamfer AP of the oracle pseudo-labels and the post-processing time per keyframe."""

    full: ChamferApResult  # full BEV range
    observed: ChamferApResult  # GT restricted to the oracle's mask (not off-world / buildings)
    tokens: tuple[str, ...]  # keyframes scored, in visiting order
    post_seconds: np.ndarray  # (K,) wall clock of postprocess per keyframe
    post_cpu_seconds: np.ndarray  # (K,) process CPU time of postprocess per keyframe
    coverage: np.ndarray  # (K,) oracle mask coverage

    def timing(self) -> dict[str, float]:
        """Milliseconds per keyframe: median and 90th percentile, wall clock and CPU."""
        out = {}
        for name, v in (("wall", self.post_seconds), ("cpu", self.post_cpu_seconds)):
            out[f"{name}_median_ms"] = 1e3 * float(np.median(v)) if len(v) else float("nan")
            out[f"{name}_p90_ms"] = 1e3 * float(np.percentile(v, 90)) if len(v) else float("nan")
        return out

    def to_dict(self) -> dict:
        return {
            "full": self.full.to_dict(),
            "observed": self.observed.to_dict(),
            "num_keyframes": len(self.tokens),
            "post_ms_per_keyframe": self.timing(),
            "mean_coverage": float(np.mean(self.coverage)) if len(self.coverage) else float("nan"),
        }


def evaluate_oracle(
    world: WorldConfig,
    cfg: PostConfig | None = None,
    split: str = "all",
    every: int = 1,
    grid: BevGrid | None = None,
    pad_px: int = PSEUDO_LABEL_PAD_PX,
) -> OracleEvaluation:
    """Oracle pseudo-labels of every `every`-th keyframe of `split`, scored against the GT.

    Only postprocess is timed (the true BEV raster is the input, not part of the stage)."""
    grid = grid or pseudo_label_grid()
    preds: dict[str, Sequence[ScoredElement]] = {}
    gts: dict[str, VectorMap] = {}
    masks: dict[str, BevMask] = {}
    tokens, wall, cpu, coverage = [], [], [], []
    for location, key in world_keyframes(world, split, every):
        class_map = oracle_class_map(location, key.ego_to_world, grid, pad_px)
        t0, c0 = time.perf_counter(), time.process_time()
        label = postprocess(class_map, None, cfg, grid, pad_px)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        preds[key.token] = [ScoredElement(e.cls, e.points, 1.0) for e in label.vectors.elements]
        gts[key.token] = gt_in_ego(location, key.ego_to_world)
        masks[key.token] = BevMask(label.mask, grid)
        tokens.append(key.token)
        coverage.append(label.coverage)
    if not tokens:
        raise ValueError(f"world {world.name!r} has no keyframes in split {split!r}")
    return OracleEvaluation(
        full=evaluate_chamfer_ap(preds, gts),
        observed=evaluate_chamfer_ap(preds, gts, masks=masks),
        tokens=tuple(tokens),
        post_seconds=np.asarray(wall),
        post_cpu_seconds=np.asarray(cpu),
        coverage=np.asarray(coverage),
    )


def markdown_report(evaluation: OracleEvaluation, title: str) -> str:
    """AP table (percent; full range and observed area) and the post-processing time."""
    t = evaluation.timing()
    return (
        f"## {title}\n\n"
        + markdown_table([evaluation.full, evaluation.observed], per_threshold=True)
        + f"\n{len(evaluation.tokens)} keyframes, mean oracle coverage {np.mean(evaluation.coverage):.3f}. "
        + f"Post-processing per keyframe: median {t['wall_median_ms']:.1f} ms wall clock "
        + f"({t['cpu_median_ms']:.1f} ms CPU), 90th percentile {t['wall_p90_ms']:.1f} ms "
        + f"({t['cpu_p90_ms']:.1f} ms CPU).\n"
    )
