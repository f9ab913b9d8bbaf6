"""The one way kernel wrappers launch warp kernels on torch tensors (every engine/kernels wrapper).

Library code takes the device from its data: a torch tensor on 'cuda:1' runs its warp
kernels on warp's 'cuda:1' and on torch's current stream there (`exec_of`). Launches go
through `Launcher`, which records a warp launch command once per kernel, device and
thread and then only overwrites its parameters: `wp.launch` packs and checks every
argument on every call, `wp.from_torch` / `wp.stream_from_torch` cost microseconds per
tensor and register a new Stream per call, which dominates paths that launch a handful of
kernels per call. Arguments are bare array descriptors (`desc`, `desc2d`, `desc_nd`),
Python scalars, or warp structs filled with descriptors (`StructArgs`). A descriptor is
only valid for the tensor's current storage and layout; warp does not check descriptors
at launch, so callers pass tensors whose dtype and shape match the kernel argument.
"""

from __future__ import annotations

import contextlib
import threading

import torch
import warp as wp

from engine.kernels.device import init_warp

_DEVICES: dict[torch.device, wp.context.Device] = {}
_STREAMS: dict[tuple[int, int], wp.Stream] = {}
_ARRAY_T = None


def wp_float(dtype: torch.dtype):
    """The warp scalar type of a float32 / float64 torch dtype (TypeError otherwise)."""
    if dtype == torch.float32:
        return wp.float32
    if dtype == torch.float64:
        return wp.float64
    raise TypeError(f"warp kernels here need float32 or float64 tensors, got {dtype}")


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


def desc_nd(t: torch.Tensor):
    """N-D descriptor of a tensor of scalars with its own strides (any layout torch can view)."""
    es = t.element_size()
    return _array_type()(t.data_ptr(), 0, t.ndim, tuple(t.shape), tuple(s * es for s in t.stride()))


class StructArgs:
    """A warp struct argument filled field by field with descriptors and scalars.

    `wp.launch` accepts it as it accepts a struct instance (through `__ctype__`), and replayed
    launches take its ctypes structure directly, so array fields never go through warp.array.
    """

    __slots__ = ("_c",)

    def __init__(self, struct, **fields):
        self._c = struct.ctype()
        for k, v in fields.items():
            setattr(self._c, k, v)

    def __ctype__(self):
        return self._c


class Launcher:
    """Replays launches of one warp kernel with new arguments.

    The first call per device records a `wp.launch(..., record_cmd=True)` command; later
    calls overwrite its parameters in place (`set_param_at_index_from_ctype`: descriptors,
    struct arguments and Python scalars only) and relaunch it. Commands are per thread (they
    hold mutable parameter blocks).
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
                cmd.set_param_at_index_from_ctype(i, a.__ctype__() if isinstance(a, StructArgs) else a)
            if entry[1] != dim:
                cmd.set_dim(dim)
                entry[1] = dim
        cmd.launch(stream)


@contextlib.contextmanager
def cuda_graph_capture(graph: "torch.cuda.CUDAGraph", stream: "torch.cuda.Stream"):
    """Capture the torch and warp work issued on `stream` (made current) into `graph`.

    Warp joins torch's capture as an external one (wp.capture_begin(external=True)), so its
    sort takes graph allocations and the kernels' modules stay loaded while the graph lives.
    Everything inside must be free of host syncs and allocations outside torch's graph pool:
    run it once eagerly on the same stream first (kernel loads, per-stream buffers).
    """
    ws = wp.stream_from_torch(stream)
    # thread-local: other threads (the next group's loader, the autograd thread) may allocate meanwhile
    capture = torch.cuda.graph(graph, stream=stream, capture_error_mode="thread_local")
    with wp.ScopedStream(ws, sync_enter=False), capture:
        wp.capture_begin(stream=ws, force_module_load=False, external=True, capture_mode=wp.CaptureMode.THREAD_LOCAL)
        try:
            yield
        finally:
            wp.capture_end(stream=ws)
