"""The model's forward and backward with fewer host launches on a GPU: CUDA graphs or torch.compile.

The tiny model's step is bound by the host issuing kernels (forward and backward cost the
same at batch 1 and 64 on an H200), so both switches attack launches, not arithmetic:
- train.cuda_graphs: torch.cuda.make_graphed_callables captures the model's forward and
  backward once, at the shape of a full batch of the device data path (static shapes), and
  replays them; any other shape (an epoch's last, partial batch) runs eagerly on the same
  parameters. The capture's warm-up passes would move BatchNorm's running statistics:
  they are restored afterwards. A capture that fails (an op that cannot be captured) is
  logged and the run stays eager.
- train.compile: torch.compile of the model with the given mode ("default",
  "reduce-overhead" (CUDA graphs of the compiled pieces), "max-autotune-no-cudagraphs").
  The warp kernels (the LSS splat) are graph breaks.
The assignment, the losses and the optimiser step stay eager either way: they are a few
hundred launches without host synchronisation (plain assignment) next to the model's
thousands.
"""

from __future__ import annotations

import logging

import torch
from torch import nn

from mapping.model.model import MapOutputs
from mapping.train.config import COMPILE_MODES

log = logging.getLogger("mapping.train")


class _TensorOutputs(nn.Module):
    """The model with a tuple of tensors as output (what make_graphed_callables takes)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, images, intrinsics, cam_to_ego, img_aug):
        o = self.model(images, intrinsics, cam_to_ego, img_aug)
        return o.cls_logits, o.points, o.bev_seg, o.pv_seg, o.depth_logits


class GraphedModel:
    """model(images, intrinsics, cam_to_ego, img_aug) -> MapOutputs, replayed from CUDA graphs at the captured
    input shapes (captured on the first call at full batch size), eager at any other."""

    def __init__(self, model: nn.Module, batch_size: int, amp: bool):
        self.model, self.batch_size, self.amp = model, batch_size, amp
        self.graphed = None
        self.shapes: tuple | None = None
        self.failed: str | None = None  # why there is no graph

    def _autocast(self):
        return torch.autocast("cuda", dtype=torch.float16, enabled=self.amp, cache_enabled=False)

    def _capture(self, args: tuple[torch.Tensor, ...]) -> None:
        buffers = {k: v.clone() for k, v in self.model.named_buffers()}
        try:
            with self._autocast():
                self.graphed = torch.cuda.make_graphed_callables(_TensorOutputs(self.model), args, num_warmup_iters=3)
            self.shapes = tuple(a.shape for a in args)
            log.info("train.cuda_graphs: model forward and backward captured at %s", [tuple(s) for s in self.shapes])
        except Exception as e:  # noqa: BLE001 (any capture failure: the run goes on eagerly)
            self.failed = f"{type(e).__name__}: {e}"
            log.warning("train.cuda_graphs: capture failed, training eagerly (%s)", self.failed)
        finally:
            with torch.no_grad():
                for k, v in self.model.named_buffers():
                    v.copy_(buffers[k])

    def __call__(self, images, intrinsics, cam_to_ego, img_aug) -> MapOutputs:
        args = (images, intrinsics, cam_to_ego, img_aug)
        if self.graphed is None and self.failed is None and images.shape[0] == self.batch_size:
            if images.device.type != "cuda":
                self.failed = "CUDA graphs need a CUDA device"
            else:
                self._capture(args)
        if self.graphed is not None and tuple(a.shape for a in args) == self.shapes:
            with self._autocast():
                cls_logits, points, bev_seg, pv_seg, depth_logits = self.graphed(*args)
            m = self.model
            return MapOutputs(cls_logits, points, bev_seg, pv_seg, depth_logits, m.depth_bins, m.bev_grid,
                              m.feature_stride)  # fmt: skip
        return self.model(*args)


def compiled(model: nn.Module, mode: str) -> nn.Module:
    """torch.compile(model, mode) for a mode of COMPILE_MODES ("off": the model itself)."""
    if mode not in COMPILE_MODES:
        raise ValueError(f"train.compile must be one of {COMPILE_MODES}, got {mode!r}")
    return model if mode == "off" else torch.compile(model, mode=mode)
