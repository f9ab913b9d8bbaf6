"""Atomic file writes, readers that name the file they choke on, and config hashing.

Every artifact is written to a temporary file in the target folder and renamed into
place, so a crash never leaves a half-written file under its final name. Folders of
many files are built under a temporary name and renamed once complete.

Temporaries are named `.<final name>.<host>~<pid>~<random>.tmp` (files) and `.partial`
(folders): the next atomic_directory of the same final name removes the partial folders
that a killed process left (remove_stale_temporaries: this host and a pid that is gone; other
hosts' after STALE_TEMP_S), without touching those of a live process building it right now.
References read from a store's files are confined to the store's folder (`confined`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import hashlib
import json
import os
import shutil
import socket
import tempfile
import time
from pathlib import Path
from typing import Any, BinaryIO, Iterator

import cv2
import numpy as np


class DataError(ValueError):
    """A file on disk is missing, unreadable or not what its format says."""


def _read_umask() -> int:
    mask = os.umask(0o022)  # the umask can only be read by setting it: once, at import
    os.umask(mask)
    return mask


_UMASK = _read_umask()
# mkstemp / mkdtemp create 0600 / 0700 entries; a renamed temporary gets the mode that open() /
# mkdir() would have given the final name, so stores and caches stay readable on shared machines.
FILE_MODE = 0o666 & ~_UMASK
DIR_MODE = 0o777 & ~_UMASK


STALE_TEMP_S = 24 * 3600.0  # a temporary of another host (or without an owner) older than this is stale
_OWNER_SEP = "~"


def _owner_tag() -> str:
    return f"{socket.gethostname()}{_OWNER_SEP}{os.getpid()}{_OWNER_SEP}"


def _temp_sibling(path: Path) -> Path:
    """A new empty file beside `path` (same folder, hidden name) to write and then os.replace onto it."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{_owner_tag()}", suffix=".tmp", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, FILE_MODE)
    return Path(tmp)


def pid_alive(pid: int) -> bool:
    """Whether a process of this host with that pid exists (one of another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _is_stale(tmp: Path, suffix: str) -> bool:
    """Whether a temporary `.<name>.<host>~<pid>~<random><suffix>` was left by a process that is gone."""
    parts = tmp.name[: -len(suffix)].rsplit(_OWNER_SEP, 2)
    if len(parts) == 3 and parts[0].endswith(f".{socket.gethostname()}") and parts[1].isdigit():
        return not pid_alive(int(parts[1]))
    try:
        return time.time() - tmp.stat().st_mtime > STALE_TEMP_S  # another host's, or an older naming without owner
    except FileNotFoundError:
        return False


def remove_stale_temporaries(folder: str | os.PathLike, name: str | None = None) -> list[Path]:
    """Remove the temporaries (files and .partial folders) in `folder` of the final name `name` (of any name
    for None) whose writer is gone (see the module docstring); returns what was removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for suffix in (".tmp", ".partial"):
        for tmp in folder.glob(f".{glob.escape(name)}.*{suffix}" if name is not None else f".*{suffix}"):
            if not _is_stale(tmp, suffix):
                continue
            if tmp.is_dir():
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def safe_name(name: str, where: str) -> str:
    """`name` when it can be one path component (a token, trip, location or camera name that caches use as a
    file or folder name): not empty, no '/' or '\\', not '.' or '..'; DataError otherwise."""
    if not isinstance(name, str) or not name or name in (".", "..") or any(c in name for c in "/\\\0"):
        raise DataError(f"{where}: {name!r} cannot be a file name (empty, '.', '..', or holds '/', '\\' or NUL)")
    return name


def confined(root: str | os.PathLike, ref: str, where: str) -> Path:
    """root / ref for a relative reference that stays inside root (no absolute path, no '..' out of it).

    Lexical: symbolic links inside root (a data folder linked from elsewhere) are followed as usual.
    """
    if not isinstance(ref, str) or not ref:
        raise DataError(f"{where}: expected a file reference relative to {root}, got {ref!r}")
    norm = os.path.normpath(ref)
    if os.path.isabs(ref) or norm == ".." or norm.startswith(".." + os.sep) or norm == ".":
        raise DataError(f"{where}: file reference {ref!r} leaves its folder {root} (absolute or '..')")
    return Path(root) / norm


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """A binary file object whose contents replace `path` when the block succeeds (written to a
    temporary sibling, then renamed); on an error the temporary is removed and `path` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_sibling(path)
    try:
        with open(tmp, "wb") as f:
            yield f
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_file(path) as f:
        f.write(data)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot serialise {type(obj).__name__} to JSON")


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, json.dumps(obj, default=_json_default, indent=1).encode())


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: not valid JSON ({e})") from e


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """PNG (or JPEG by suffix) written atomically; RGB (H, W, 3) uint8, or (H, W) uint8/uint16."""
    path = Path(path)
    img = image[..., ::-1] if image.ndim == 3 else image  # cv2 stores BGR
    ok, buf = cv2.imencode(path.suffix, np.ascontiguousarray(img))
    if not ok:
        raise DataError(f"{path}: could not encode image of shape {image.shape} {image.dtype}")
    atomic_write_bytes(path, buf.tobytes())


def read_image(path: str | os.PathLike, *, rgb: bool | None = None) -> np.ndarray:
    """Read an image written by write_image; colour images come back RGB."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image file not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError(f"{path}: not a readable image (corrupt or truncated?)")
    if img.ndim == 3:
        img = img[..., ::-1].copy()
    if rgb is True and img.ndim != 3:
        raise DataError(f"{path}: expected a colour image, got shape {img.shape}")
    if rgb is False and img.ndim != 2:
        raise DataError(f"{path}: expected a single-channel image, got shape {img.shape}")
    return img


DEPTH_SCALE = 256.0  # uint16 depth PNG: value / 256 = metres (KITTI convention), 0 = no return


def write_depth(path: str | os.PathLike, depth: np.ndarray) -> None:
    d = np.clip(np.nan_to_num(depth, nan=0.0) * DEPTH_SCALE, 0, 65535).round().astype(np.uint16)
    write_image(path, d)


def read_depth(path: str | os.PathLike) -> np.ndarray:
    d = read_image(path, rgb=False)
    if d.dtype != np.uint16:
        raise DataError(f"{path}: depth must be a uint16 PNG, got {d.dtype}")
    return d.astype(np.float32) / DEPTH_SCALE


def write_array(path: str | os.PathLike, array: np.ndarray) -> None:
    with atomic_file(path) as f:
        np.save(f, array, allow_pickle=False)


def read_array(path: str | os.PathLike, *, ndim: int | None = None, last_dim: int | None = None) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: array file not found")
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise DataError(f"{path}: not a readable .npy array ({e})") from e
    if ndim is not None and arr.ndim != ndim:
        raise DataError(f"{path}: expected a {ndim}-d array, got shape {arr.shape}")
    if last_dim is not None and arr.shape[-1] != last_dim:
        raise DataError(f"{path}: expected last dimension {last_dim}, got shape {arr.shape}")
    return arr


def config_hash(obj: Any, length: int = 12) -> str:
    """Stable hash of a config (dataclass / dict / list of plain values)."""
    if dataclasses.is_dataclass(obj):
        obj = dataclasses.asdict(obj)
    text = json.dumps(obj, sort_keys=True, default=_json_default, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:length]


@contextlib.contextmanager
def atomic_directory(final: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary sibling folder; rename it to `final` when the block succeeds.

    Stale temporary folders of `final` from crashed runs are removed first (remove_stale_temporaries);
    an existing `final` is replaced only after the new one is complete.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(final.parent, final.name)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.{_owner_tag()}", suffix=".partial", dir=final.parent))
    os.chmod(tmp, DIR_MODE)
    try:
        yield tmp
        if final.exists():
            old = final.with_name(f".{final.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def exclusive_lock(path: str | os.PathLike) -> Iterator[None]:
    """Hold an advisory lock on `path` (created if missing) for the block; other holders wait.

    Processes that would build the same cached artifact (torchrun ranks, multirun jobs on one
    machine) take it so that one builds and the others then find the artifact done. Where the
    filesystem refuses flock (some network filesystems), the block runs unlocked: the atomic
    renames still keep every artifact whole, only the work may be done twice.
    """
    import fcntl  # noqa: PLC0415 (POSIX only; imported where used)

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        except OSError:
            yield
            return
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)
