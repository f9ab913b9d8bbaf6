"""Paths in a committed report that name no folder of the machine it was built on.

A report (docs/results/<preset>/) is committed, so its commands, statuses, summaries and preset
must read the same on every clone. Absolute paths are rewritten against three bases, in this
order: the repository root (the commands run there) -> a relative path; the report's data root
(its `data_root=` override) -> ``$PMT_DATA_ROOT``; the report's runs folder -> ``$REPORT_RUNS_DIR``.
A path under none of them is left as it is.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

DATA_ROOT_VAR, RUNS_DIR_VAR = "$PMT_DATA_ROOT", "$REPORT_RUNS_DIR"
_END = r"(?=$|[\s'\",;:)\]}|])"  # what may follow a path


def data_root_of(overrides: Iterable[str]) -> str | None:
    """The `data_root=` value of a list of overrides (the last one wins), or None."""
    found = [o.split("=", 1)[1] for o in overrides if o.startswith("data_root=")]
    return found[-1] if found else None


@dataclass(frozen=True)
class Portable:
    bases: tuple[tuple[str, str], ...]  # (absolute folder, what stands for it), tried in order

    @staticmethod
    def of(repo: str | Path, data_root: str | Path | None = None, runs_root: str | Path | None = None) -> "Portable":
        bases = [(Path(repo).absolute().as_posix(), "")]
        for folder, var in ((data_root, DATA_ROOT_VAR), (runs_root, RUNS_DIR_VAR)):
            if folder is not None and Path(folder).is_absolute():
                bases.append((Path(folder).as_posix().rstrip("/") or "/", var))
        return Portable(tuple(bases))

    def text(self, s: str) -> str:
        """Every absolute path under a base in `s` rewritten (see the module docstring)."""
        for folder, var in self.bases:
            if folder == "/":
                continue
            below = re.escape(folder) + "/"
            s = re.sub(rf"(?<![\w./-]){below}", var + "/" if var else "", s)
            s = re.sub(rf"(?<![\w./-]){re.escape(folder)}{_END}", var or ".", s)
        return s

    def value(self, obj):
        """text() applied to every string of a JSON-like value."""
        if isinstance(obj, str):
            return self.text(obj)
        if isinstance(obj, dict):
            return {k: self.value(v) for k, v in obj.items()}
        if isinstance(obj, (list, tuple)):
            return [self.value(v) for v in obj]
        return obj
