"""Training step time of the online map model, plain one-to-one vs mask-aware, with a breakdown.

Synthetic batch: 6 level cameras evenly spread in yaw at the input size (img_aug identity),
random pixels, G random target elements per sample (polylines of 20 points, a few closed
ped crossings), a BEV mask observing a random half-plane for the mask-aware mode, random
PV / depth targets. Each mode runs the Trainer's step (forward under autocast on CUDA with
--amp, assignment per decoder layer and sample, losses, backward, clipping, AdamW) after
warm-up; medians per phase (synchronised), and the ratio of every mode to `plain`,
measured in the same process, the modes taking turns step by step (round-robin).

    PYTHONPATH=. python scripts/bench_train.py --preset r50 --device cuda --batch 4 --amp   # GPU numbers
    PYTHONPATH=. python scripts/bench_train.py --preset tiny --device cpu --height 56 --width 200
Modes: plain (Hungarian, MapTRv2 losses), plain_dice (+ rendered Dice cost 10 and loss 15),
mask_aware (hybrid assignment + masked Dice / BEV / focal exclusion); the default set.
mask_aware_before / plain_before: the same losses with the assignment as it ran before
the batched pass (split, costs and problem one (layer, sample) at a time; mask-aware:
the program left after the bound always to CP-SAT, on a thread pool), the baselines of
the speed-up in one process. mask_aware_dice_before: mask_aware with the Dice loss as it
ran before the one-pass version (one raster pass per decoder layer and sample).
The assign column is also printed as a share of the step.
"""

from __future__ import annotations

import argparse
import math
import statistics
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir

from benchmarks.harness import Phases, device_name, interleaved_times, write_json
from mapping.configs import register_configs, to_dataclass
from mapping.conventions import MASK_SPLIT_SHAPE, POLYGON_CLASSES, normalize_points
from mapping.geometry import resample_polyline
from mapping.model import MapModel, ModelConfig
from mapping.train.assign import AssignConfig, CostConfig, assign
from mapping.train.config import LossConfig, TrainConfig
from mapping.train.assign.costs import build_problem
from mapping.train.dataset import Batch
from mapping.train.losses import MapCriterion, _resized_mask
from mapping.train.losses_raster import rendered_dice_loss
from mapping.train.assign.matching import Matching, hungarian_match, make_assigner, split_predictions
from mapping.train.trainer import build_optimizer

CONF = Path(__file__).resolve().parents[1] / "conf"
MODES = {
    "plain": (AssignConfig(mask_aware=False, cost=CostConfig(dice_weight=0.0)), LossConfig()),
    "plain_dice": (AssignConfig(mask_aware=False), LossConfig(dice_weight=15.0)),
    "mask_aware": (
        AssignConfig(mask_aware=True),
        LossConfig(dice_weight=15.0, dir_mode="self", dir_weight=0.002, bev_masked=True, cls_exclude_masked=True),
    ),
    "plain_before": (AssignConfig(mask_aware=False, cost=CostConfig(dice_weight=0.0)), LossConfig()),
    "mask_aware_before": (
        AssignConfig(mask_aware=True, enumeration_limit=0),
        LossConfig(dice_weight=15.0, dir_mode="self", dir_weight=0.002, bev_masked=True, cls_exclude_masked=True),
    ),
}
MODES["mask_aware_dice_before"] = MODES["mask_aware"]
DEFAULT_MODES = ["plain", "plain_dice", "mask_aware"]


class PerSampleDiceCriterion(MapCriterion):
    """The criterion with its Dice as it ran before the one-pass version: one soft-raster pass
    per (decoder layer, sample), each rendering that sample's labels again (the former path)."""

    def _dice(self, outputs, batch: Batch, positives) -> torch.Tensor:
        c = self.cfg
        per_layer = []
        for layer, (pos_b, pos_i, groups, _) in enumerate(positives):
            total = outputs.points.new_zeros((), dtype=torch.float32)
            for b in range(batch.size):
                rows = [(i, g) for bb, i, g in zip(pos_b, pos_i, groups) if bb == b]
                if not rows:
                    continue
                classes, label_uv = batch.labels(b)
                observed = _resized_mask(batch.bev_mask[b], c.dice_shape)
                loss = rendered_dice_loss(
                    outputs.points[layer, b, [i for i, _ in rows]].float(), label_uv.float(),
                    torch.isin(classes, torch.tensor(sorted(POLYGON_CLASSES), device=classes.device)),
                    [g for _, g in rows], observed, c.dice_shape, c.tau_line, c.tau_polygon,
                )  # fmt: skip
                total = total + loss.sum()
            per_layer.append(total)
        return torch.stack(per_layer)


CRITERIA = {"mask_aware_dice_before": PerSampleDiceCriterion}


class PerProblemAssigner:
    """The mask-aware assignment one (layer, sample) at a time, solved on a thread pool (the former path)."""

    def __init__(self, cfg: AssignConfig):
        self.cfg, self.pool = cfg, ThreadPoolExecutor(max_workers=cfg.num_threads)

    def __call__(self, outputs, batch: Batch) -> list[list[Matching]]:
        problems = []
        for layer in range(outputs.num_layers):
            for b in range(batch.size):
                logits = outputs.cls_logits[layer, b].detach().float()
                points = outputs.points[layer, b].detach().float()
                one = torch.zeros(points.shape[0], dtype=torch.long, device=points.device)
                split = split_predictions(points, logits, batch.bev_mask[b][None], one)
                problems.append(build_problem(logits, points, *batch.labels(b), split, self.cfg.cost))
        results = list(self.pool.map(lambda p: assign(p, self.cfg), problems))
        flat = [Matching(r, p.subsegment_counts() == 0) for r, p in zip(results, problems)]
        return [flat[k : k + batch.size] for k in range(0, len(flat), batch.size)]


class PerProblemHungarian:
    """The plain assignment one (layer, sample) at a time: costs, copy, Hungarian (the former path)."""

    def __init__(self, cfg: AssignConfig):
        self.cost = cfg.cost

    def __call__(self, outputs, batch: Batch) -> list[list[Matching]]:
        q = outputs.points.shape[2]
        return [
            [Matching(hungarian_match(outputs.cls_logits[layer, b], outputs.points[layer, b], *batch.labels(b),
                                      self.cost), np.zeros(q, bool)) for b in range(batch.size)]
            for layer in range(outputs.num_layers)
        ]  # fmt: skip


def make_mode_assigner(mode: str, cfg: AssignConfig, device: torch.device):
    before = {"mask_aware_before": PerProblemAssigner, "plain_before": PerProblemHungarian}
    return before[mode](cfg) if mode in before else make_assigner(cfg, device)


def load_preset(name: str, overrides: list[str]) -> ModelConfig:
    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(None, overrides=[f"+model={name}", *overrides])
    return to_dataclass(cfg.model, ModelConfig)


def _rig(n: int, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    h, w = hw
    k = np.array([[0.8 * w, 0.0, w / 2], [0.0, 0.8 * w, h / 2], [0.0, 0.0, 1.0]])
    mats = []
    for i in range(n):
        yaw = 2 * math.pi * i / n
        c, s = math.cos(yaw), math.sin(yaw)
        t = np.eye(4)
        t[:3, :3] = [[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]]
        t[:3, 3] = [c, s, 1.6]
        mats.append(t)
    return np.stack([k] * n), np.stack(mats)


def _elements(rng: np.random.Generator, g: int, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    classes = rng.choice([0, 0, 2, 2, 1], size=g)
    pts = []
    for c in classes:
        if c == 1:
            x, y = rng.uniform(-25, 25), rng.uniform(-12, 12)
            ring = np.array([[x, y - 4], [x + 3, y - 4], [x + 3, y + 4], [x, y + 4]])
            pts.append(resample_polyline(ring, num_points, closed=True))
        else:
            a, b = rng.uniform([-30, -15], [30, 15]), rng.uniform([-30, -15], [30, 15])
            mid = (a + b) / 2 + rng.normal(0, 2, 2)
            pts.append(resample_polyline(np.stack([a, mid, b]), num_points))
    return classes, normalize_points(np.stack(pts)).astype(np.float32)


def make_batch(model: MapModel, b: int, n: int, hw: tuple[int, int], g: int, rng: np.random.Generator) -> Batch:
    k, c2e = _rig(n, hw)
    fh, fw = model.feature_shape(hw)
    d = model.depth_bins.num_bins
    hb, wb = model.bev_grid.shape
    classes, points = zip(*[_elements(rng, g, model.cfg.decoder.num_points) for _ in range(b)])
    mask = np.zeros((b, *MASK_SPLIT_SHAPE), bool)
    rows, cols = np.meshgrid(np.arange(MASK_SPLIT_SHAPE[0]), np.arange(MASK_SPLIT_SHAPE[1]), indexing="ij")
    for i in range(b):  # a random half-plane through the centre: about half the range observed
        a = rng.uniform(0, 2 * np.pi)
        mask[i] = (rows - MASK_SPLIT_SHAPE[0] / 2) * np.cos(a) + (cols - MASK_SPLIT_SHAPE[1] / 2) * np.sin(a) > 0
    t = torch.from_numpy
    return Batch(
        tokens=tuple(f"s{i}" for i in range(b)),
        images=torch.rand(b, n, 3, *hw),
        intrinsics=t(k).float().expand(b, -1, -1, -1).contiguous(),
        cam_to_ego=t(c2e).float().expand(b, -1, -1, -1).contiguous(),
        img_aug=torch.eye(3).expand(b, n, 3, 3).contiguous(),
        label_classes=t(np.stack(classes)).long(),
        label_points=t(np.stack(points)),
        bev_seg=(torch.rand(b, 3, hb, wb) < 0.05).float(),
        bev_seg_valid=torch.ones(b, hb, wb, dtype=torch.bool),
        bev_mask=t(mask),
        pv_seg=(torch.rand(b, n, 3, fh, fw) < 0.1).float(),
        pv_valid=torch.ones(b, n, fh, fw, dtype=torch.bool),
        depth=torch.randint(-1, d, (b, n, fh, fw)),
        coverage=t(mask.mean((1, 2))).float(),
    )


PHASES = ("forward", "assign", "loss", "backward_step", "total")


class ModeStep:
    """One mode's training step on the shared model: its assigner, criterion, optimiser and
    gradient scaler, and the per-phase times of the steps after warm-up."""

    def __init__(self, model, mode: str, amp: bool):
        assign_cfg, loss_cfg = MODES[mode]
        self.model, self.amp = model, amp
        self.assigner = make_mode_assigner(mode, assign_cfg, next(model.parameters()).device)
        self.criterion = CRITERIA.get(mode, MapCriterion)(loss_cfg)
        self.opt = build_optimizer(model, TrainConfig(), fused=next(model.parameters()).device.type == "cuda")
        self.scaler = torch.amp.GradScaler("cuda", enabled=amp)
        self.phases = Phases(next(model.parameters()).device, PHASES)

    def __call__(self, batch, record: bool) -> None:
        model, opt, scaler, phase = self.model, self.opt, self.scaler, self.phases
        phase.recording = record
        with phase("total"):
            with phase("forward"), torch.autocast("cuda", dtype=torch.float16, enabled=self.amp):
                out = model(batch.images, batch.intrinsics, batch.cam_to_ego, batch.img_aug)
            with phase("assign", sync_end=False):  # the assigner's host time; its queued work counts in loss
                matchings = self.assigner(out, batch)
            with phase("loss", sync_start=False):
                losses = self.criterion(out, batch, matchings)
            with phase("backward_step"):
                opt.zero_grad(set_to_none=True)
                scaler.scale(losses.total).backward()
                scaler.unscale_(opt)
                torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
                scaler.step(opt)
                scaler.update()


def time_modes(model, batch, modes, device, amp: bool, warmup: int, iters: int) -> dict[str, dict[str, float]]:
    """Median seconds per phase of each mode's step. The modes take turns step by step
    (round-robin), so that drift of the machine (clocks, other jobs, allocator state) hits
    every mode alike instead of whichever ran last; each keeps its own optimiser state."""
    steps = {m: ModeStep(model, m, amp) for m in modes}
    for it in range(warmup + iters):
        for step in steps.values():
            step(batch, record=it >= warmup)
    return {m: s.phases.medians() for m, s in steps.items()}


def time_assigners(model, batch, modes, device, amp: bool, warmup: int, iters: int) -> dict[str, dict[str, float]]:
    """The assignment phase alone on one forward's outputs, the modes interleaved round-robin
    (so that other load on the machine hits them alike): median and min seconds."""
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.float16, enabled=amp):
        out = model(batch.images, batch.intrinsics, batch.cam_to_ego, batch.img_aug)
    assigners = {m: make_mode_assigner(m, MODES[m][0], device) for m in modes}
    calls = {m: (lambda a=a: a(out, batch)) for m, a in assigners.items()}
    times = interleaved_times(calls, device, warmup, iters, sync_end=False)  # host time, as in a step's assign phase
    return {m: {"assign_median": statistics.median(t), "assign_min": min(t)} for m, t in times.items()}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="r50")
    p.add_argument("--device", default="auto")
    p.add_argument("--height", type=int, default=450)
    p.add_argument("--width", type=int, default=800)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--cameras", type=int, default=6)
    p.add_argument("--labels", type=int, default=15, help="target elements per sample")
    p.add_argument("--modes", nargs="+", default=DEFAULT_MODES, choices=list(MODES))
    p.add_argument("--amp", action="store_true", help="fp16 autocast (CUDA only)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    p.add_argument("--assign-only", action="store_true", help="time only the assignment phase of each mode")
    p.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. model.decoder.layers=3")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device == "auto":
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(args.device)
    amp = args.amp and device.type == "cuda"
    torch.manual_seed(0)
    model = MapModel(load_preset(args.preset, args.overrides)).to(device).train()
    rng = np.random.default_rng(0)
    batch = make_batch(model, args.batch, args.cameras, (args.height, args.width), args.labels, rng).to(device)
    name = device_name(device)
    print(f"{args.preset} train step, batch {args.batch} x {args.cameras} cams {args.height}x{args.width}, "
          f"{args.labels} labels/sample, amp {amp}, device {name}")  # fmt: skip
    if args.assign_only:
        results = time_assigners(model, batch, args.modes, device, amp, args.warmup, args.iters)
        for mode, r in results.items():
            print(f"{mode:>17}: assign median {r['assign_median'] * 1e3:8.1f} ms  min {r['assign_min'] * 1e3:8.1f} ms")
    else:
        results = time_modes(model, batch, args.modes, device, amp, args.warmup, args.iters)
        base = results.get("plain", next(iter(results.values())))["total"]
        for mode, r in results.items():
            parts = "  ".join(f"{k} {v * 1e3:7.1f} ms" for k, v in r.items())
            print(f"{mode:>17}: {parts}  ratio {r['total'] / base:.2f}x  assign share {r['assign'] / r['total']:.0%}")
    record = {"device": name, "args": vars(args) | {"out": str(args.out)}, "median_s": results}
    write_json(args.out, record)
    return record


if __name__ == "__main__":
    main()
