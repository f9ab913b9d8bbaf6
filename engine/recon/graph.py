"""A reconstruction's fused step replayed as one CUDA graph (StepEngine.cuda_graph; CUDA only).

Every shape of a step is fixed by the camera setup and the padded cull list, so the whole
step (cull lookup, fused inputs, binning, rasterisation, losses, backward, Adam, running
losses) is captured once per reconstruction and replayed with the view index and the z rate
written into device tensors. Warp launches join torch's capture on the same stream
(engine.kernels.launch.cuda_graph_capture). The
warm-up steps before the capture run eagerly on the same stream (optimiser state, kernel
loads, the key capacity, per-stream buffers), and so does every step if a capture fails.

The one thing a graph cannot do is size the tile-key buffers: binning runs deferred
(engine.kernels.surfel_binning.deferred_key_checks) with a capacity fixed at capture. The
captured step compares the key count with it and, on overflow, Adam skips the update on the
device (its found_inf input, as under AMP) and the running losses stay; the host reads the
flag after each replay, grows the capacity, captures again and redoes the view. So a step
of the graph computes what an eager step computes (up to float rounding: atomics, the z rate
as a float32 tensor), and the step order is kept. One host wait per step remains (the flag).
"""

from __future__ import annotations

import contextlib
import warnings

import torch

from engine.kernels.launch import cuda_graph_capture
from engine.kernels.surfel_api import make_views
from engine.kernels.surfel_binning import deferred_key_checks, key_capacity, reserve_capacity, round_capacity

_STREAMS: dict[str, list] = {}  # device -> streams of released graphs (reused: warp caches buffers per stream)
HEADROOM = 1.15  # key capacity at the first capture: this much above the largest of the warm-up steps
MAX_RECAPTURES = 8  # per step: more means a capacity that keeps overflowing (a bug, not a scene)
EMA = 0.9  # as engine.recon.optimize.EMA


class StepGraph:
    """The captured step of one Reconstruction (engine.recon.optimize), replayed on its own stream."""

    def __init__(self, recon):
        self.recon = recon
        dev = recon.model.z.device
        self.device = dev
        free = _STREAMS.setdefault(str(dev), [])
        self.stream = free.pop() if free else torch.cuda.Stream(dev)
        self.vi = torch.zeros(1, dtype=torch.long, device=dev)
        self.lr = torch.zeros((), dtype=torch.float32, device=dev)
        self.flag = torch.zeros(1, dtype=torch.int32, pin_memory=True)
        self.event = torch.cuda.Event()
        self.graph = None
        self.parts = None
        self.captures = 0
        self.replays = 0
        self.error: str | None = None  # why capturing failed (the steps then stay eager)
        cams = recon.views.camera(0, recon.cfg.near, recon.cfg.far)
        self.config = make_views(cams, torch.float32, dev).config  # the camera setup's key-capacity entry
        self._need = 0  # the most tile keys a step of this setup needed so far
        self._checks = []

    @contextlib.contextmanager
    def eager(self):
        """Run an eager step on the graph's stream (as the capture will), ordered with the current stream."""
        cur = torch.cuda.current_stream(self.device)
        self.stream.wait_stream(cur)
        with torch.cuda.stream(self.stream):
            yield
        cur.wait_stream(self.stream)
        self._need = max(self._need, key_capacity(self.config) or 0)

    def _capture(self) -> None:
        r, dev = self.recon, self.device
        if self.captures == 0:
            reserve_capacity(self.config, int(self._need * HEADROOM))
        else:
            reserve_capacity(self.config, round_capacity(self._need))
        self.stream.wait_stream(torch.cuda.current_stream(dev))  # eager work before: done first
        opt = r.optimizer
        for g in opt.param_groups:
            if g["name"] == "z":
                g["lr"] = self.lr
        opt.zero_grad(set_to_none=True)  # the captured backward allocates .grad in the graph's pool
        graph = torch.cuda.CUDAGraph()
        with cuda_graph_capture(graph, self.stream):
            with deferred_key_checks() as checks:
                total, parts = r.fused_losses(r.step_inputs(self.vi))
            total.backward()
            overflow = torch.zeros(1, dtype=torch.bool, device=dev)
            for c in checks:
                overflow |= c.num_keys() > c.capacity
            opt.found_inf = overflow.float()
            try:
                opt.step()
            finally:
                del opt.found_inf
            r.ema.copy_(torch.where(overflow, r.ema, EMA * r.ema + (1 - EMA) * parts))
            self.flag.copy_(overflow.to(torch.int32), non_blocking=True)
        self.graph, self.parts, self._checks = graph, parts, checks
        self.captures += 1

    def _launch(self, i: int, lr: float) -> None:
        with torch.cuda.stream(self.stream):
            self.vi.fill_(i)
            self.lr.fill_(lr)
            self.graph.replay()
            self.event.record(self.stream)

    def _finish(self) -> bool:
        """Wait for the replay; False if its tile keys overflowed (then nothing was updated)."""
        self.event.synchronize()
        self.replays += 1
        if int(self.flag[0]) == 0:
            return True
        self._need = max([self._need] + [int(c.num_keys().item()) for c in self._checks])
        self.graph = None  # the next launch captures with a grown capacity
        return False

    def start(self, i: int, lr: float) -> bool:
        """Queue the step of view i at z rate lr (capturing first if needed); False if no graph could be
        captured (self.error says why: the steps stay eager)."""
        if self.graph is None and not self._try_capture():
            return False
        self._launch(i, lr)
        return True

    def end(self, i: int, lr: float) -> torch.Tensor | None:
        """Wait for the started step; on overflow grow the key buffers, capture again and redo it.
        Returns its (5,) losses, or None if capturing again failed (then run the step eagerly)."""
        for _ in range(MAX_RECAPTURES):
            if self._finish():
                return self.parts.clone()
            if not self._try_capture():
                return None
            self._launch(i, lr)
        raise RuntimeError(f"view {i}: tile keys overflowed {MAX_RECAPTURES} captures in a row")

    def _try_capture(self) -> bool:
        try:
            self._capture()
            return True
        except Exception as e:  # noqa: BLE001 (any capture failure: stay eager, say why once)
            self.error = f"{type(e).__name__}: {e}"
            warnings.warn(f"CUDA graph capture of the reconstruction step failed, steps stay eager: {self.error}",
                          RuntimeWarning, stacklevel=3)
            self._restore()
            return False

    def release(self) -> None:
        """After the reconstruction's last step: drop the graph and hand the stream on (to the next group's)."""
        self.graph = self.parts = None
        self._checks = []
        if self.stream is not None:
            self.stream.synchronize()
            _STREAMS.setdefault(str(self.device), []).append(self.stream)
            self.stream = None
        self.recon.graph = None  # further steps (none are expected) run eagerly

    def _restore(self) -> None:
        """After a failed capture: the optimiser as the eager steps expect it."""
        opt = self.recon.optimizer
        opt.zero_grad(set_to_none=True)
        self.graph = None
        torch.cuda.synchronize(self.device)
        for g in opt.param_groups:
            if isinstance(g["lr"], torch.Tensor):
                g["lr"] = float(g["lr"])
