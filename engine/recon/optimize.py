"""Optimisation of a surfel field against camera images, segmentations and (optionally) LiDAR.

One step = one image (batch of 1, as the reference): cull the surfels to the view's
ground box, render colour + class probabilities + depth in one pass, and minimise

    rgb_weight * L1(exp(a) I + b, image) + semantic_weight * NLL(composited probs, seg)
    + smooth_weight * sum (z_nb - z)^2 (4-neighbours) + lidar_weight * sum (z - z_lidar)^2

over the loss mask (rendered depth in (depth_min, depth_max), segmentation not MASK,
opened; alpha above loss_min_alpha), with colour and probabilities divided by alpha when
coverage_normalised (see ReconConfig). Adam (eps 1e-15) with a learning rate per parameter
group; the z rate decays
log-linearly from lr_z_init * extent to lr_z_final * extent over all steps (3DGS's
schedule without delay), extent = 1.1 x the largest camera distance from their mean.
Epochs visit every view once in an order drawn from (seed, epoch), so a run is a pure
function of its inputs and config: on CPU it is bitwise deterministic, and a run resumed
from a checkpoint (written atomically every checkpoint_every steps) equals one that was
never interrupted.

How a step runs is cfg.engine's (engine.recon.config.StepEngine; the same step up to float
rounding): the glue around the renderer as fused warp kernels (engine.recon.fused, the
default) or as the former torch ops; on CUDA the fused step replays as one CUDA graph per
reconstruction (engine.recon.graph). `optimise_many` interleaves several reconstructions'
steps (each as it runs alone).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from engine.kernels.surfel_cameras import PerspectiveCameras
from engine.kernels.surfel_raster import render_surfels
from engine.recon import fused as FU
from engine.recon import losses as L
from engine.recon.config import ReconConfig
from engine.recon.field import SurfelGrid, build_surfel_grid
from engine.recon.graph import StepGraph
from engine.recon.model import Exposure, SurfelModel, camera_extent
from engine.recon.records import OptimiseStats
from engine.recon.views import (
    ReconViews, box_capacity, cull_table, cull_view, cull_view_static, lidar_targets, view_row,
)  # fmt: skip

LOSS_NAMES = ("total", "rgb", "semantic", "smooth", "lidar")
EMA = 0.9  # running-loss decay of the progress bar
MIN_EXTENT = 1.0  # metres: a parked car's views still move z


@dataclass(frozen=True)
class StepInputs:
    """What a step reads of its view: fixed shapes when culled through a padded list (a CUDA graph's inputs)."""

    idx: torch.Tensor  # (M,) int32 culled surfel indices, padding after `count`
    count: torch.Tensor  # (1,) int32 number of real entries
    camera: PerspectiveCameras  # the view (one camera)
    image: torch.Tensor  # (H, W, 3) uint8
    seg: torch.Tensor  # (H, W) uint8 road classes
    exposure_a: torch.Tensor  # (3,) the view's exposure parameters (differentiable rows of Exposure)
    exposure_b: torch.Tensor


class Reconstruction:
    """Model, exposure, views, optimiser and step counter of one reconstruction."""

    def __init__(self, model: SurfelModel, views: ReconViews, cfg: ReconConfig,
                 lidar_z: np.ndarray | None = None, lidar_has: np.ndarray | None = None,
                 static_cull: bool | None = None):
        """static_cull: cull into a fixed-size, padded index list (no host sync per step, so the host
        can queue steps ahead of the GPU); default on CUDA. The renders are the same either way. The
        fused engine looks every view's cull up in a table built here when it fits (cfg.engine.cull_table_mib):
        exact rows without a host sync, or padded rows for a CUDA graph; static_cull then has no effect."""
        if not isinstance(cfg, ReconConfig):
            raise TypeError(f"cfg must be a ReconConfig, got {type(cfg).__name__}")
        dev = model.z.device
        if views.device != dev:
            raise ValueError(f"views are on {views.device}, the model on {dev}")
        self.model, self.views, self.cfg = model, views, cfg
        self.exposure = Exposure(views.num_exposures, device=dev)
        n = model.num_surfels
        if (lidar_z is None) != (lidar_has is None):
            raise ValueError("lidar_z and lidar_has come together")
        if lidar_z is not None and (np.shape(lidar_z) != (n,) or np.shape(lidar_has) != (n,)):
            raise ValueError(f"lidar_z / lidar_has must be ({n},), got {np.shape(lidar_z)} / {np.shape(lidar_has)}")
        self.use_lidar = cfg.lidar_weight > 0 and lidar_z is not None and bool(np.any(lidar_has))
        if self.use_lidar:
            self.lidar_z = torch.as_tensor(lidar_z, dtype=torch.float32, device=dev)
            self.lidar_has = torch.as_tensor(lidar_has, dtype=torch.float32, device=dev)
        self.extent = max(camera_extent(views.cam_centres), MIN_EXTENT)
        static = dev.type == "cuda" if static_cull is None else static_cull
        eng = cfg.engine
        box = (cfg.cull_ahead, cfg.cull_behind, cfg.cull_width)
        graph = dev.type == "cuda" and eng.fused and eng.cuda_graph
        self.cull = cull_table(model.xy, views, *box, eng.cull_table_mib * 2**20) if eng.fused else None
        self.cull_capacity = None  # the padded list's length, or None: exact culling
        if self.cull is not None:
            self.cull_capacity = self.cull.capacity
        elif static or graph:
            self.cull_capacity = box_capacity(model.xy, views, *box)
        self.total_steps = cfg.epochs * views.num_views
        self.step_index = 0
        self.ema = torch.zeros(len(LOSS_NAMES), dtype=torch.float32, device=dev)
        self._order: tuple[int | None, list[int]] = (None, [])  # (epoch, its view order), computed on demand
        m = model
        groups = [("class", m.class_logits, cfg.lr_class), ("rgb", m.rgb_logits, cfg.lr_rgb),
                  ("opacity", m.opacity_logits, cfg.lr_opacity), ("scale", m.log_scales, cfg.lr_scale),
                  ("rotation", m.quats, cfg.lr_rotation), ("z", m.z, self.z_lr(0)),
                  ("exposure_a", self.exposure.a, cfg.lr_exposure), ("exposure_b", self.exposure.b, cfg.lr_exposure)]
        # fused: one elementwise kernel per group (CPU and CUDA), several times faster than the per-tensor loop;
        # capturable (CUDA) only lets a CUDA graph capture the step, the eager update is the same
        self.optimizer = torch.optim.Adam([{"params": [p], "lr": lr, "name": name} for name, p, lr in groups],
                                          eps=cfg.adam_eps, fused=True, capturable=dev.type == "cuda")
        self._exposure_ids = torch.tensor(views.exposure, dtype=torch.long).to(dev)
        self.graph = StepGraph(self) if graph else None  # captures the step after cfg.engine.graph_warmup steps
        self._started: tuple[int, torch.Tensor | None] | None = None  # (view, eager losses) between start / end

    def z_lr(self, step: int) -> float:
        c = self.cfg
        if c.lr_z_init == 0:
            return 0.0
        t = min(max(step / max(self.total_steps, 1), 0.0), 1.0)
        return self.extent * math.exp((1 - t) * math.log(c.lr_z_init) + t * math.log(c.lr_z_final))

    def order(self, epoch: int) -> list[int]:
        """The views of an epoch in the order it visits them (a function of seed and epoch only)."""
        if self._order[0] != epoch:
            g = torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + epoch)
            self._order = (epoch, torch.randperm(self.views.num_views, generator=g).tolist())
        return self._order[1]

    def view_losses(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(total loss, (5,) detached [total, rgb, semantic, smooth, lidar]) of view i."""
        if self.cfg.engine.fused:
            return self.fused_losses(self.step_inputs(i))
        return self.torch_losses(i)

    def step_inputs(self, i: int | torch.Tensor) -> StepInputs:
        """View i's inputs to the fused step; i a Python int, or a (1,) int64 device tensor (then everything has
        fixed shapes and no host sync: the CUDA graph's path)."""
        c, m, v = self.cfg, self.model, self.views
        dev = m.z.device
        if self.cull is not None:
            if isinstance(i, int):  # the row's real entries only (their count is known on the host)
                idx, count = self.cull.idx[i, : self.cull.host_counts[i]], self.cull.counts[i : i + 1]
            else:
                idx, count = view_row(self.cull.idx, i), self.cull.counts.index_select(0, i)
        elif self.cull_capacity is None:
            idx = cull_view(m.xy, v, i, c.cull_ahead, c.cull_behind, c.cull_width).to(torch.int32)
            count = torch.full((1,), idx.shape[0], dtype=torch.int32, device=dev)
        else:
            idx64, valid = cull_view_static(m.xy, v, i, c.cull_ahead, c.cull_behind, c.cull_width,
                                            self.cull_capacity)
            idx, count = idx64.to(torch.int32), valid.sum(dtype=torch.int32).reshape(1)
        if isinstance(i, int):
            cam = v.camera(i, c.near, c.far)
            e = v.exposure[i]
            ea, eb = self.exposure.a[e], self.exposure.b[e]
        else:
            cam = PerspectiveCameras(v.intrinsics.index_select(0, i), v.world_to_cam.index_select(0, i), v.width,
                                     v.height, c.near, c.far)
            e = self._exposure_ids.index_select(0, i)
            ea, eb = self.exposure.a.index_select(0, e)[0], self.exposure.b.index_select(0, e)[0]
        return StepInputs(idx, count, cam, view_row(v.images, i), view_row(v.segs, i), ea, eb)

    def fused_losses(self, inp: StepInputs) -> tuple[torch.Tensor, torch.Tensor]:
        """view_losses of the fused engine (engine.recon.fused), from step_inputs."""
        c, m = self.cfg, self.model
        lz, lh = (self.lidar_z, self.lidar_has) if self.use_lidar else (None, None)
        *render_in, z_sums = FU.step_inputs(m.z, m.quats, m.log_scales, m.opacity_logits, m.rgb_logits,
                                            m.class_logits, m.xy, inp.idx, inp.count, m.neighbours, lz, lh)
        out = render_surfels(*render_in, inp.camera)
        feat, depth, alpha = out.features[0], out.depth[0], out.alpha[0]
        mask = L.loss_mask(depth, inp.seg, c.depth_min, c.depth_max, c.open_px) * (alpha.detach() > c.loss_min_alpha)
        sums = FU.pixel_losses(feat, alpha, inp.exposure_a, inp.exposure_b, mask, inp.image, inp.seg,
                               c.coverage_normalised)
        n = mask.sum()
        rgb, sem = sums[0] / (3.0 * n).clamp_min(1.0), sums[1] / n.clamp_min(1.0)
        smooth, lidar = z_sums[0], z_sums[1]
        total = c.rgb_weight * rgb + c.semantic_weight * sem + c.smooth_weight * smooth + c.lidar_weight * lidar
        return total, torch.stack([total, rgb, sem, smooth, lidar]).detach()

    def torch_losses(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """view_losses of the former engine: torch ops around the renderer (StepEngine.fused = False)."""
        c, m, v = self.cfg, self.model, self.views
        if self.cull_capacity is None:
            idx, valid = cull_view(m.xy, v, i, c.cull_ahead, c.cull_behind, c.cull_width), None
        else:
            idx, valid = cull_view_static(m.xy, v, i, c.cull_ahead, c.cull_behind, c.cull_width, self.cull_capacity)
        out = render_surfels(*m.render_inputs(idx, valid), v.camera(i, c.near, c.far))
        feat, depth, alpha = out.features[0], out.depth[0], out.alpha[0]
        seg = v.segs[i].long()
        mask = L.loss_mask(depth, seg, c.depth_min, c.depth_max, c.open_px) * (alpha.detach() > c.loss_min_alpha)
        if c.coverage_normalised:
            feat = feat / alpha.clamp_min(L.LOG_EPS)[..., None]
        image = v.images[i].to(feat.dtype) / 255.0
        rgb = L.masked_l1(self.exposure(v.exposure[i], feat[..., :3]), image, mask)
        sem = L.semantic_nll(feat[..., 3:], seg, mask)
        smooth = L.z_smoothness(m.z, m.neighbours, idx, valid)
        lidar = L.z_lidar(m.z, self.lidar_z, self.lidar_has, idx, valid) if self.use_lidar else smooth.new_zeros(())
        total = c.rgb_weight * rgb + c.semantic_weight * sem + c.smooth_weight * smooth + c.lidar_weight * lidar
        return total, torch.stack([total, rgb, sem, smooth, lidar]).detach()

    def step(self, i: int) -> torch.Tensor:
        """One Adam step on view i; returns the (5,) detached losses (with static culling: no host sync;
        with a CUDA graph one, for the graph's key-overflow check)."""
        self.start_step(i)
        return self.end_step()

    def start_step(self, i: int) -> None:
        """Queue the step on view i (a CUDA graph replays on its own stream; other steps run here and now).
        end_step finishes it: several reconstructions' steps can be in flight between the two."""
        if self._started is not None:
            raise RuntimeError("start_step: the previous step was not ended")
        g = self.graph
        if g is not None and self.step_index >= self.cfg.engine.graph_warmup and g.error is None:
            if g.start(i, self.z_lr(self.step_index)):
                self._started = (i, None)
                return
        if g is None:
            self._started = (i, self._eager_step(i))
        else:
            with g.eager():
                self._started = (i, self._eager_step(i))

    def end_step(self) -> torch.Tensor:
        """Finish the started step; its (5,) detached losses."""
        if self._started is None:
            raise RuntimeError("end_step: no step was started")
        i, parts = self._started
        self._started = None
        if parts is not None:
            return parts
        parts = self.graph.end(i, self.z_lr(self.step_index))
        if parts is None:  # the graph broke down (capturing again failed): this step runs eagerly
            with self.graph.eager():
                return self._eager_step(i)
        self.step_index += 1
        return parts

    def _eager_step(self, i: int) -> torch.Tensor:
        for g in self.optimizer.param_groups:
            if g["name"] == "z":
                g["lr"] = self.z_lr(self.step_index)
        total, parts = self.view_losses(i)
        total.backward()
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        # in place: a captured step graph updates this tensor
        self.ema.copy_(parts if self.step_index == 0 else EMA * self.ema + (1 - EMA) * parts)
        self.step_index += 1
        return parts

    def state_dict(self) -> dict:
        opt = self.optimizer.state_dict()
        for g in opt["param_groups"]:  # a graph's z rate is a device tensor: store the number
            if isinstance(g["lr"], torch.Tensor):
                g["lr"] = float(g["lr"])
        return {"step": self.step_index, "model": self.model.state_dict(), "exposure": self.exposure.state_dict(),
                "optimizer": opt, "ema": self.ema, "config": self.cfg.optimisation_dict(),
                "num_surfels": self.model.num_surfels, "num_views": self.views.num_views}

    def load_state_dict(self, state: dict, where: str = "checkpoint") -> None:
        for key, mine in (("config", self.cfg.optimisation_dict()), ("num_surfels", self.model.num_surfels),
                          ("num_views", self.views.num_views)):
            if state.get(key) != mine:
                raise ValueError(f"{where}: {key} does not match this reconstruction (stored {state.get(key)!r}, "
                                 f"expected {mine!r})")
        self.model.load_state_dict(state["model"])
        self.exposure.load_state_dict(state["exposure"])
        capturable = [g["capturable"] for g in self.optimizer.param_groups]
        self.optimizer.load_state_dict(state["optimizer"])
        for g, cap in zip(self.optimizer.param_groups, capturable):  # this process's choice, not the writer's
            g["capturable"] = cap
        self.ema.copy_(state["ema"])
        self.step_index = int(state["step"])
        if self.graph is not None:  # the optimiser's state tensors were replaced: capture again
            self.graph.graph = None


def make_reconstruction(ego_to_world: np.ndarray, views: ReconViews, cfg: ReconConfig,
                        lidar_points: np.ndarray | None = None, num_classes: int = 6,
                        grid: SurfelGrid | None = None, static_cull: bool | None = None) -> Reconstruction:
    """Meshgrid along the poses (P, 4, 4) of every trip, model on the views' device, LiDAR targets.

    lidar_points: (Q, 3) world-frame road returns, or None (no LiDAR term). grid: the
    meshgrid when already built from these poses with cfg.spacing / cfg.radius.
    """
    grid = build_surfel_grid(ego_to_world, cfg.spacing, cfg.radius) if grid is None else grid
    if not np.isclose(grid.spacing, cfg.spacing):
        raise ValueError(f"grid spacing {grid.spacing} differs from recon.spacing {cfg.spacing}")
    model = SurfelModel(grid, num_classes, opacity_init=cfg.opacity_init, scale_init=cfg.scale_init,
                        device=views.device)
    if lidar_points is None or cfg.lidar_weight == 0:
        return Reconstruction(model, views, cfg, static_cull=static_cull)
    z, has = lidar_targets(grid.means[:, :2], lidar_points, cfg.lidar_max_distance)
    return Reconstruction(model, views, cfg, z, has, static_cull=static_cull)


def save_checkpoint(path: str | os.PathLike, recon: Reconstruction) -> None:
    """torch.save to a temporary file beside path, then rename: a crash never leaves half a checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.save(recon.state_dict(), tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load_checkpoint(path: str | os.PathLike, recon: Reconstruction) -> None:
    """Continue the optimisation saved in `path` (read weights-only by mapping.data.checkpoint; errors name it)."""
    from mapping.data.checkpoint import load_checkpoint as load_safely  # noqa: PLC0415 (the one checkpoint loader)

    state = load_safely(path, "reconstruction checkpoint", map_location=recon.model.z.device)
    if not isinstance(state, dict):
        raise ValueError(f"reconstruction checkpoint: {path}: expected a dict of fields, got {type(state).__name__}")
    recon.load_state_dict(state, where=str(path))


def _graph_state(recon: Reconstruction) -> str:
    g = recon.graph
    if g is None:
        return "off"
    if g.error is not None:
        return f"failed: {g.error}"
    return "captured" if g.captures else "off"


def optimise(recon: Reconstruction, checkpoint: str | os.PathLike | None = None, *, stop_after: int | None = None,
             progress: bool = True, desc: str = "recon") -> OptimiseStats:
    """Run (or resume, from `checkpoint` when it exists) the optimisation to its last step.

    stop_after: end after this many steps of this call (an interruption, for tests and
    time-boxed jobs), checkpointing first.
    """
    return optimise_many([recon], [checkpoint], stop_after=stop_after, progress=progress, desc=desc)[0]


class OptimiseRun:
    """One reconstruction's optimisation as rounds of one step each (optimise_many and the label pipeline's
    groups in flight): load the checkpoint, start / end steps, checkpoint, finish with its stats."""

    def __init__(self, recon: Reconstruction, checkpoint: str | os.PathLike | None = None,
                 stop_after: int | None = None):
        self.recon, self.checkpoint, self.stop_after = recon, checkpoint, stop_after
        if checkpoint is not None and Path(checkpoint).is_file():
            load_checkpoint(checkpoint, recon)
        self.done, self.seconds = 0, 0.0
        self._t0: float | None = None  # the clock starts with the first step (not while waiting to run)

    @property
    def running(self) -> bool:
        r = self.recon
        return r.step_index < r.total_steps and (self.stop_after is None or self.done < self.stop_after)

    def start(self) -> None:
        r = self.recon
        if self._t0 is None:
            self._t0 = time.perf_counter()
        epoch, k = divmod(r.step_index, r.views.num_views)
        r.start_step(r.order(epoch)[k])

    def end(self) -> None:
        r = self.recon
        r.end_step()
        self.done += 1
        if self.checkpoint is not None and r.step_index % r.cfg.checkpoint_every == 0:
            save_checkpoint(self.checkpoint, r)

    def finish(self, concurrent: int = 1) -> OptimiseStats:
        """After the last step: synchronise, checkpoint, and the stats of this run."""
        r = self.recon
        _synchronize(r)
        self.seconds = time.perf_counter() - self._t0 if self.done and self._t0 is not None else 0.0
        state = _graph_state(r)
        if r.graph is not None:
            r.graph.release()
        if self.checkpoint is not None and self.done:
            save_checkpoint(self.checkpoint, r)
        return OptimiseStats(self.done, self.seconds, self.done / self.seconds if self.seconds > 0 else 0.0,
                             dict(zip(LOSS_NAMES, r.ema.tolist())), concurrent, state)


def optimise_many(recons: list[Reconstruction], checkpoints: list | None = None, *, stop_after: int | None = None,
                  progress: bool = True, desc: str = "recon") -> list[OptimiseStats]:
    """optimise() for several reconstructions at once, their steps interleaved: each round starts one step of
    every unfinished reconstruction, then ends them (CUDA graphs replay on their own streams, so small
    views of several groups share the GPU). Each reconstruction runs exactly the steps it runs alone.

    checkpoints: one path (or None) per reconstruction; stop_after: steps per reconstruction in this call.
    """
    from tqdm import tqdm  # only the loop needs it; the GPU bundle's benchmark drives Reconstruction.step

    checkpoints = list(checkpoints) if checkpoints is not None else [None] * len(recons)
    if len(checkpoints) != len(recons):
        raise ValueError(f"checkpoints: one per reconstruction ({len(recons)}), got {len(checkpoints)}")
    runs = [OptimiseRun(r, ck, stop_after) for r, ck in zip(recons, checkpoints)]
    bar = tqdm(total=sum(r.total_steps for r in recons), initial=sum(r.step_index for r in recons), desc=desc,
               unit="it", disable=not progress, leave=False)
    stats: list[OptimiseStats | None] = [None] * len(runs)
    active = [j for j, run in enumerate(runs) if run.running]
    try:
        while active:
            for j in active:
                runs[j].start()
            for j in active:
                runs[j].end()
                bar.update(1)
                r = recons[j]
                if len(runs) == 1 and r.step_index % r.cfg.log_every == 0:
                    bar.set_postfix({n: f"{x:.4g}" for n, x in zip(LOSS_NAMES, r.ema.tolist())}, refresh=False)
            for j in active:
                if not runs[j].running:
                    stats[j] = runs[j].finish(len(runs))
            active = [j for j in active if stats[j] is None]
    finally:
        bar.close()
    return [s if s is not None else run.finish(len(runs)) for s, run in zip(stats, runs)]


def _synchronize(recon: Reconstruction) -> None:
    if recon.views.device.type == "cuda":
        torch.cuda.synchronize(recon.views.device)
