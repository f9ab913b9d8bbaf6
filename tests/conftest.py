"""Shared fixtures: device parametrisation for kernel tests, small data roots."""

from __future__ import annotations

import os  # noqa: F401

import numpy as np
import pytest


from engine.kernels.device import available_devices  # noqa: E402

DEVICES = available_devices()


def pytest_generate_tests(metafunc):
    # `device` parametrises over every available warp device: cpu always, cuda:N where present.
    if "device" in metafunc.fixturenames:
        params = [pytest.param(d, marks=pytest.mark.cuda) if d.startswith("cuda") else d for d in DEVICES]
        metafunc.parametrize("device", params)


def pytest_collection_modifyitems(config, items):
    skip_cuda = pytest.mark.skip(reason="no CUDA device")
    has_cuda = any(d.startswith("cuda") for d in DEVICES)
    for item in items:
        if "cuda" in item.keywords and not has_cuda:
            item.add_marker(skip_cuda)


@pytest.fixture
def rng():
    return np.random.default_rng(0)
