"""Checkpoint files (.pt): the one loader for every checkpoint this project reads.

Every checkpoint is read by `load_checkpoint`, which runs `torch.load(weights_only=True)`:
its unpickler builds tensors and storages, dtypes, plain containers (dict, OrderedDict,
list, tuple, set), numbers, strings, None and the types in ALLOWED_GLOBALS, and refuses any
other global a pickle names (a class to build, a callable to call such as os.system)
before anything in the file runs. This project's checkpoints (the trainer's, train.init_from
and train.extend_by_steps_of sources, the reconstruction's checkpoint.pt and field.pt,
torchvision backbone weights) hold only those, so ALLOWED_GLOBALS is empty; a type a
future checkpoint needs is added there, by name, with a reason.

Errors are CheckpointError (a DataError, so a ValueError) naming the file, what reads it
(`what`, e.g. "train.init_from") and what is wrong: missing, empty, truncated or corrupt,
not a torch file, or holding a global outside the allow-list.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from mapping.data.io import DataError

# Types beyond torch's weights-only set that checkpoints may hold (none today; see the module docstring).
ALLOWED_GLOBALS: tuple[Any, ...] = ()


class CheckpointError(DataError):
    """A checkpoint file is missing, unreadable, or holds something the safe loader refuses."""


def _reason(e: BaseException) -> str:
    """The informative line of torch's weights-only message (its first lines are boilerplate)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    for ln in lines:
        if "GLOBAL" in ln:
            return ln
    for i, ln in enumerate(lines):
        if ln.endswith("WeightsUnpickler error:") and i + 1 < len(lines):
            return lines[i + 1]
        if "WeightsUnpickler error:" in ln:
            return ln.split("WeightsUnpickler error:", 1)[1].strip()
    return lines[0] if lines else type(e).__name__


def load_checkpoint(path: str | os.PathLike, what: str = "checkpoint", map_location: Any = "cpu",
                    allowed: Sequence[Any] = ()) -> Any:
    """The object saved in `path`, loaded weights-only (see the module docstring); CheckpointError otherwise.

    allowed: globals allowed for this call on top of ALLOWED_GLOBALS.
    """
    path = Path(path)
    where = f"{what}: {path}"
    if not path.is_file():
        raise CheckpointError(f"{where}: no checkpoint file there")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{where}: empty file (0 bytes; an interrupted copy?)")
    try:
        with torch.serialization.safe_globals([*ALLOWED_GLOBALS, *allowed]):
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        reason = _reason(e)
        if "GLOBAL" in reason:
            raise CheckpointError(
                f"{where}: refused, it names a type or function outside the weights-only allow-list ({reason}); "
                "nothing in it was run. Checkpoints hold tensors and plain containers only"
            ) from None
        raise CheckpointError(f"{where}: not a torch checkpoint ({reason})") from None
    except EOFError:
        raise CheckpointError(f"{where}: truncated (the file ends inside its data)") from None
    except RuntimeError as e:  # the zip reader: truncated or corrupt archive
        raise CheckpointError(f"{where}: truncated or corrupt ({str(e).splitlines()[0]})") from None
    except (OSError, ValueError, TypeError, AttributeError, ImportError, IndexError, KeyError) as e:
        raise CheckpointError(f"{where}: not a torch checkpoint ({type(e).__name__}: {e})") from None


def require_fields(ckpt: Any, fields: Sequence[str], path: str | os.PathLike, what: str = "checkpoint") -> Mapping:
    """ckpt as a mapping holding every one of `fields`; CheckpointError naming the file and the first one missing."""
    if not isinstance(ckpt, Mapping):
        raise CheckpointError(f"{what}: {path}: expected a dict of fields {list(fields)}, got {type(ckpt).__name__}")
    for key in fields:
        if key not in ckpt:
            raise CheckpointError(f"{what}: {path}: checkpoint has no field {key!r}")
    return ckpt
