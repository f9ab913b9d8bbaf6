"""Device and stream helpers shared by every kernel wrapper.

Library code takes the device from its data: a torch tensor on 'cuda:1' runs its
warp kernels on warp's 'cuda:1' and on torch's current stream there.
"""

from __future__ import annotations

import functools
import os

import warp as wp


@functools.cache
def init_warp() -> None:
    """Initialise warp once, quietly unless WARP_VERBOSE is set."""
    if not os.environ.get("WARP_VERBOSE"):
        wp.config.log_level = wp.LOG_WARNING
    wp.init()


def available_devices() -> list[str]:
    """Warp device names usable here: 'cpu' always, then every CUDA device."""
    init_warp()
    return [str(d) for d in wp.get_devices()]


def cuda_available() -> bool:
    return any(d.startswith("cuda") for d in available_devices())


def warp_device(tensor_or_device) -> wp.context.Device:
    """The warp device matching a torch tensor or a torch/warp device name."""
    init_warp()
    import torch

    dev = tensor_or_device.device if isinstance(tensor_or_device, torch.Tensor) else tensor_or_device
    if isinstance(dev, torch.device):
        return wp.device_from_torch(dev)
    return wp.get_device(str(dev))


def warp_stream(device: wp.context.Device):
    """Warp stream wrapping torch's current stream on a CUDA device (None on CPU)."""
    if not device.is_cuda:
        return None
    import torch

    return wp.stream_from_torch(torch.cuda.current_stream(device=torch.device(str(device))))


class on_torch_stream:
    """Context: launches on `device` go to torch's current stream there."""

    def __init__(self, device: wp.context.Device):
        self._device = device
        self._ctx = None

    def __enter__(self):
        stream = warp_stream(self._device)
        self._ctx = wp.ScopedStream(stream) if stream is not None else wp.ScopedDevice(self._device)
        self._ctx.__enter__()
        return self._device

    def __exit__(self, *exc):
        return self._ctx.__exit__(*exc)
