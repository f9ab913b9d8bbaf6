"""Warp start-up and the devices it sees; kernels launch on torch tensors through engine.kernels.launch.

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
