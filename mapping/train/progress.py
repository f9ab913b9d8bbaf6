"""Progress bars of training and evaluation (tqdm, as the simulation and reconstruction stages).

A bar shows steps done, rate and ETA on an interactive terminal and stays quiet where stderr is
not a terminal (log files, report subprocesses, CI: tqdm's disable=None); the trainer's periodic
log lines carry the progress there. While a bar is open, log records are written above it
instead of through it (tqdm's logging_redirect_tqdm).
"""

from __future__ import annotations

import logging
from contextlib import contextmanager, nullcontext

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm


def progress_bar(enabled: bool = True, **kwargs) -> tqdm:
    """A tqdm bar, shown only when enabled and stderr is interactive."""
    return tqdm(disable=None if enabled else True, dynamic_ncols=True, **kwargs)


@contextmanager
def bar_and_logs(enabled: bool = True, **kwargs):
    """A progress_bar with the root logger's console output routed above it while it is open."""
    bar = progress_bar(enabled, **kwargs)
    try:
        with logging_redirect_tqdm([logging.root]) if not bar.disable else nullcontext():
            yield bar
    finally:
        bar.close()
