"""Warp start-up and the devices it sees; kernels launch on torch tensors through engine.kernels.launch.

Library code takes the device from its data: a torch tensor on 'cuda:1' runs its
warp kernels on warp's 'cuda:1' and on torch's current stream there.
"""

from __future__ import annotations

import ctypes
import functools
import logging
import os
import sys
import tempfile

import warp as wp

log = logging.getLogger(__name__)
# what warp's native init prints (to the process's stderr, not through Python) on a machine without
# the NVIDIA driver; on a CPU-only machine that is the expected state, not a fault
NO_DRIVER_WARNING = "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"
_DRIVER_LIBS = ("nvcuda.dll",) if sys.platform == "win32" else ("libcuda.so", "libcuda.so.1")


def cuda_driver_loadable() -> bool:
    """Whether the NVIDIA driver library loads here (warp's own probe, without its warning)."""
    for name in _DRIVER_LIBS:
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


def _init_without_driver_warning() -> None:
    """wp.init() with native stderr captured; every line but the missing-driver warning is passed on."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            lines = captured.read().decode("utf-8", "replace").splitlines(keepends=True)
            rest = "".join(line for line in lines if not line.startswith(NO_DRIVER_WARNING))
            if rest:
                sys.stderr.write(rest)
                sys.stderr.flush()


@functools.cache
def init_warp() -> None:
    """Initialise warp once, quietly unless WARP_VERBOSE is set.

    Quiet means: warp's banner is off, and on a machine without the NVIDIA driver (checked first by
    loading it, as warp does) its "Could not find or load the NVIDIA CUDA driver" line is dropped;
    any other native message still reaches stderr. CUDA devices, when there are any, are logged.
    """
    verbose = bool(os.environ.get("WARP_VERBOSE"))
    if not verbose:
        wp.config.log_level = wp.LOG_WARNING
    if verbose or cuda_driver_loadable():
        wp.init()
    else:
        _init_without_driver_warning()
    cuda = [d for d in wp.get_devices() if d.is_cuda]
    if cuda:
        log.info("warp: %s", ", ".join(f"{d} ({d.name})" for d in cuda))


def available_devices() -> list[str]:
    """Warp device names usable here: 'cpu' always, then every CUDA device."""
    init_warp()
    return [str(d) for d in wp.get_devices()]


def cuda_available() -> bool:
    return any(d.startswith("cuda") for d in available_devices())
