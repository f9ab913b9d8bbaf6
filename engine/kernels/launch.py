"""Low-overhead glue between torch tensors and warp launches (hot paths of the renderers).

`wp.from_torch` and `wp.stream_from_torch` are general and therefore slow on a path that
launches a handful of kernels per call (a few microseconds per tensor, and a new
registered warp Stream per call), and `wp.launch` packs and checks every argument on every
call. These helpers cache what does not change between calls (the warp device of a torch
device, the warp Stream wrapping a torch stream, a recorded launch command per kernel),
build bare array descriptors directly and replay recorded launches. A descriptor is only valid for contiguous tensors whose layout
matches the kernel argument exactly (callers pass fresh or `.contiguous()` tensors); warp
does not check descriptors at launch.
"""

from __future__ import annotations

import threading

import torch
import warp as wp

from engine.kernels.device import init_warp

_DEVICES: dict[torch.device, wp.context.Device] = {}
_STREAMS: dict[tuple[int, int], wp.Stream] = {}
_ARRAY_T = None


def device_of(t: torch.Tensor) -> wp.context.Device:
    """The warp device of a tensor (cached per torch device)."""
    dev = _DEVICES.get(t.device)
    if dev is None:
        init_warp()
        dev = _DEVICES[t.device] = wp.device_from_torch(t.device)
    return dev


def stream_of(device: wp.context.Device, t: torch.Tensor) -> wp.Stream | None:
    """Warp stream wrapping torch's current stream on a CUDA device, cached per stream; None on CPU."""
    if not device.is_cuda:
        return None
    raw = _raw_stream(device.ordinal)
    key = (device.ordinal, raw)
    ws = _STREAMS.get(key)
    if ws is None:  # keeps a reference to the torch stream
        ws = _STREAMS[key] = wp.stream_from_torch(torch.cuda.current_stream(t.device))
    return ws


def _raw_stream(ordinal: int) -> int:
    # torch.cuda.current_stream() builds a Stream object (tens of microseconds); the raw handle is enough
    get = getattr(torch._C, "_cuda_getCurrentRawStream", None)
    return get(ordinal) if get is not None else torch.cuda.current_stream(ordinal).cuda_stream


def exec_of(t: torch.Tensor) -> tuple[wp.context.Device, wp.Stream | None]:
    """(warp device, warp stream) to run a tensor's kernels on: its device, torch's current stream."""
    device = device_of(t)
    return device, stream_of(device, t)


def _array_type():
    global _ARRAY_T
    if _ARRAY_T is None:  # the descriptor class, found through the public API
        init_warp()
        _ARRAY_T = type(wp.from_torch(torch.zeros(1), requires_grad=False, return_ctype=True))
    return _ARRAY_T


def desc(t: torch.Tensor, inner: int = 1):
    """1-D descriptor of a contiguous tensor read as records of `inner` scalars (a vector/matrix dtype)."""
    size = t.element_size() * inner
    return _array_type()(t.data_ptr(), 0, 1, (t.numel() // inner,), (size,))


def desc2d(t: torch.Tensor):
    """2-D descriptor of a contiguous (rows, cols) tensor of scalars."""
    es = t.element_size()
    rows, cols = t.shape
    return _array_type()(t.data_ptr(), 0, 2, (rows, cols), (cols * es, es))


class Launcher:
    """Replays launches of one warp kernel with new arguments.

    The first call per device records a `wp.launch(..., record_cmd=True)` command; later
    calls overwrite its parameters in place (`set_param_at_index_from_ctype`: descriptors and
    Python scalars only) and relaunch it, which skips `wp.launch`'s per-call argument
    packing and checks. Commands are per thread (they hold mutable parameter blocks).
    """

    def __init__(self, kernel, block_dim: int | None = None):
        self.kernel = kernel
        self.block_dim = block_dim
        self._local = threading.local()

    def __call__(self, dim, args: list, device: wp.context.Device, stream: wp.Stream | None) -> None:
        cmds = getattr(self._local, "cmds", None)
        if cmds is None:
            cmds = self._local.cmds = {}
        entry = cmds.get(device.alias)
        if entry is None:
            cmd = wp.launch(self.kernel, dim=dim, inputs=args, device=device, block_dim=self.block_dim, record_cmd=True)
            cmds[device.alias] = [cmd, dim]
        else:
            cmd = entry[0]
            for i, a in enumerate(args):
                cmd.set_param_at_index_from_ctype(i, a)
            if entry[1] != dim:
                cmd.set_dim(dim)
                entry[1] = dim
        cmd.launch(stream)
