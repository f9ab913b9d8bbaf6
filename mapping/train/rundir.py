"""A training run's folder (train.log_dir) is owned by one process at a time.

The owner holds `<log_dir>/run.lock`, a JSON record (pid, host, the pid's start time, when
it was taken, the command line) created with O_EXCL, so of two processes asking at once
exactly one gets it. A second process gets RunLockedError naming the owner and the lock
file. The lock is removed when the run ends (Trainer.fit), when the Trainer fails to start,
or at interpreter exit; a run killed with SIGKILL leaves it behind, so a lock is also taken
over when it is stale:

- written on this host and its pid is gone, or belongs to a newer process (the pid's start
  time differs: pids are reused);
- written on another host (a requeued Slurm job starts elsewhere) and its heartbeat is older
  than STALE_S: the owner touches the file every HEARTBEAT_S from a daemon thread, and
  another host's processes cannot be asked whether they live.

Within one process the lock is re-entrant (several Trainers of one run in a test or in the
semi-supervised orchestration), counted, and released by the last holder.

Folders the lock created (the run folder, and its parents that were missing) are removed
again when nothing else was written into them, so a run that fails before training leaves
no `runs/<name>/` behind.
"""

from __future__ import annotations

import atexit
import json
import logging
import os
import socket
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from mapping.data.io import DataError, pid_alive

log = logging.getLogger("mapping.train")

LOCK_FILE = "run.lock"
HEARTBEAT_S = 60.0
STALE_S = 600.0  # a lock of another host whose heartbeat is older is stale (10 heartbeats missed)


class RunLockedError(RuntimeError):
    """The run folder is in use by another live process."""


def _start_time(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (/proc/<pid>/stat field 22), None where unknown."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]  # fields after the command name; 22nd overall


@dataclass(frozen=True)
class LockOwner:
    """Who holds a run folder (the content of run.lock)."""

    pid: int
    host: str
    started: str  # UTC, ISO 8601
    pid_start: str | None  # /proc start time of pid (tells a reused pid apart); None off Linux
    command: str

    @staticmethod
    def me() -> "LockOwner":
        pid = os.getpid()
        return LockOwner(pid, socket.gethostname(), time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                         _start_time(pid), " ".join(sys.argv)[:500])

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_json(d: object, where: str) -> "LockOwner":
        if not isinstance(d, dict):
            raise DataError(f"{where}: expected a lock record object, got {type(d).__name__}")
        try:
            return LockOwner(int(d["pid"]), str(d["host"]), str(d["started"]),
                             None if d.get("pid_start") is None else str(d["pid_start"]), str(d.get("command", "")))
        except (KeyError, TypeError, ValueError) as e:
            raise DataError(f"{where}: not a lock record ({type(e).__name__}: {e})") from None

    def describe(self) -> str:
        return f"pid {self.pid} on host {self.host} since {self.started} ({self.command or 'unknown command'})"


def stale_reason(owner: LockOwner, heartbeat_age_s: float) -> str | None:
    """Why a lock of `owner` is stale, or None while its owner may be alive."""
    if owner.host == socket.gethostname():
        if not pid_alive(owner.pid):
            return f"pid {owner.pid} is gone"
        now = _start_time(owner.pid)
        if owner.pid_start is not None and now is not None and now != owner.pid_start:
            return f"pid {owner.pid} now belongs to another process"
        return None
    if heartbeat_age_s > STALE_S:
        return f"no heartbeat from host {owner.host} for {heartbeat_age_s:.0f} s (> {STALE_S:.0f} s)"
    return None


def read_owner(path: Path) -> tuple[LockOwner | None, float]:
    """(owner, heartbeat age in s) of a lock file; owner None for a file that is empty or half written."""
    try:
        text, age = path.read_text(), time.time() - path.stat().st_mtime
    except FileNotFoundError:
        return None, 0.0
    try:
        return LockOwner.from_json(json.loads(text), str(path)), age
    except (json.JSONDecodeError, DataError):
        return None, age


class RunLock:
    """Ownership of one run folder by this process (see the module docstring)."""

    _held: dict[Path, "RunLock"] = {}
    _guard = threading.Lock()

    def __init__(self, log_dir: Path, created: list[Path]):
        self.log_dir, self.path, self.created = log_dir, log_dir / LOCK_FILE, created  # folders made, deepest first
        self.count = 0
        self._stop = threading.Event()
        self._beat = threading.Thread(target=self._heartbeat, daemon=True, name=f"run-lock {log_dir.name}")

    @classmethod
    def acquire(cls, log_dir: str | os.PathLike) -> "RunLock":
        """This process's lock of log_dir (taken, or counted when it already holds it); RunLockedError if in use."""
        log_dir = Path(log_dir).absolute()
        with cls._guard:
            lock = cls._held.get(log_dir)
            if lock is None:
                created = []
                for folder in (log_dir, *log_dir.parents):
                    if folder.exists():
                        break
                    created.append(folder)
                log_dir.mkdir(parents=True, exist_ok=True)
                lock = cls(log_dir, created)
                try:
                    lock._take()
                except BaseException:
                    lock._remove_dir_if_empty()
                    raise
                cls._held[log_dir] = lock
                lock._beat.start()
            lock.count += 1
            return lock

    @staticmethod
    def check(log_dir: str | os.PathLike) -> None:
        """RunLockedError when another live process holds log_dir (nothing is created); for early checks."""
        path = Path(log_dir).absolute() / LOCK_FILE
        if Path(log_dir).absolute() in RunLock._held:
            return
        owner, age = read_owner(path)
        if owner is not None and stale_reason(owner, age) is None:
            raise _locked(path, owner)

    def _take(self) -> None:
        record = json.dumps(LockOwner.me().to_json()).encode()
        for _ in range(3):  # a stale lock is removed and the create retried; a racing process may win
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                owner, age = read_owner(self.path)
                if owner is None and age < 5.0:  # being written by its creator right now
                    time.sleep(0.2)
                    continue
                reason = "unreadable lock file" if owner is None else stale_reason(owner, age)
                if reason is None:
                    raise _locked(self.path, owner) from None
                log.warning("%s: taking over a stale lock (%s; was %s)", self.path, reason,
                            owner.describe() if owner else "unknown owner")
                self.path.unlink(missing_ok=True)
                continue
            with os.fdopen(fd, "wb") as f:
                f.write(record)
            return
        owner, _ = read_owner(self.path)
        raise _locked(self.path, owner)

    def _heartbeat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            try:
                os.utime(self.path)
            except OSError:
                return

    def release(self) -> None:
        """Drop one hold; the last removes the lock file (and the folder when the lock made it and it is empty)."""
        with RunLock._guard:
            self.count -= 1
            if self.count > 0:
                return
            RunLock._held.pop(self.log_dir, None)
            self._stop.set()
            owner, _ = read_owner(self.path)
            if owner is not None and owner.pid == os.getpid():
                self.path.unlink(missing_ok=True)
            self._remove_dir_if_empty()

    def _remove_dir_if_empty(self) -> None:
        for folder in self.created:
            try:
                folder.rmdir()  # only succeeds when empty
            except OSError:
                return


def _locked(path: Path, owner: LockOwner | None) -> RunLockedError:
    who = owner.describe() if owner is not None else "another process"
    return RunLockedError(
        f"{path.parent}: this run folder is in use by {who} (lock file {path}). Wait for that run to end, give "
        f"this run another train.name, or delete {path} if that process is gone"
    )


@atexit.register
def _release_all() -> None:
    for lock in list(RunLock._held.values()):
        lock.count = 1
        lock.release()
