"""Committed summaries of finished report runs: what a report spread over several machines is rebuilt from.

For a run folder <runs_dir>/<preset>/<id>-<hash>, the summary folder <summaries_dir>/<id>-<hash>/
holds compact JSON (floats to 6 significant digits, no indentation):
- train runs: report.json.gz, the run report (mapping.train.run_report.RunReport: counts, timings,
  per-epoch losses, every validation's AP and length diagnostics, the resolved config);
- label runs: label_eval.json.gz with what the tables read (AP per split and area, each keyframe's
  split and coverage, the group timings), without the per-keyframe post-processing times;
- run.json: the run's overrides, the equivalent command, the card it ran on, status and seconds.
The results are gzipped (`zcat` reads them): every committed byte travels with each GPU call's
working tree, and beside the 59 MiB warp bundle only ~1.5 MiB are left (docs/design.md, Benchmark).
Absolute paths are written relative to the data root (`<data_root>/...`) or the repository
(`<repo>/...`), so a summary names no machine's folders. mapping.report.collect reads a summary
like a run folder.
"""

from __future__ import annotations

import gzip
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mapping.data.io import DataError, atomic_write_bytes, read_json

SIGNIFICANT = 6
LABEL_KEYFRAME_FIELDS = ("split", "group", "coverage")


def _round(x: float) -> float:
    if not math.isfinite(x) or x == 0:
        return x
    return round(x, SIGNIFICANT - 1 - int(math.floor(math.log10(abs(x)))))


def _compact(obj: Any, roots: Mapping[str, str]) -> Any:
    if isinstance(obj, float):
        return _round(obj)
    if isinstance(obj, str):
        for root, name in roots.items():
            if root and (obj == root or obj.startswith(root.rstrip("/") + "/")):
                return name + obj[len(root.rstrip("/")):]
        return obj
    if isinstance(obj, Mapping):
        return {k: _compact(v, roots) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_compact(v, roots) for v in obj]
    return obj


def _write(path: Path, obj: Any) -> None:
    data = (json.dumps(obj, separators=(",", ":"), allow_nan=True) + "\n").encode()
    if path.suffix == ".gz":
        data = gzip.compress(data, compresslevel=9, mtime=0)  # mtime 0: the same result, the same bytes
    atomic_write_bytes(path, data)


def read_result(folder: str | Path, name: str) -> Any:
    """<folder>/<name> (a run folder's), else <folder>/<name>.gz (a summary's), parsed."""
    path = Path(folder) / name
    if path.is_file() or not path.with_name(name + ".gz").is_file():
        return read_json(path)
    gz = path.with_name(name + ".gz")
    try:
        return json.loads(gzip.decompress(gz.read_bytes()))
    except (OSError, EOFError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{gz}: not gzipped JSON ({e})") from e


def has_result(folder: str | Path, name: str) -> bool:
    return (Path(folder) / name).is_file() or (Path(folder) / f"{name}.gz").is_file()


def _roots(data_root: str | None, repo: Path) -> dict[str, str]:
    roots = {}
    if data_root:
        roots[str(Path(data_root).absolute())] = "<data_root>"
    roots[str(repo)] = "<repo>"
    return roots


def label_summary(d: Mapping) -> dict:
    """The part of a label_eval.json the report reads (and the markdown), per-keyframe times dropped."""
    keep = {k: d[k] for k in ("version", "store", "world", "mode", "overrides", "grid", "ap", "markdown") if k in d}
    keep["keyframes"] = {t: {f: k[f] for f in LABEL_KEYFRAME_FIELDS if f in k} for t, k in d.get("keyframes", {}).items()}
    timings = d.get("timings", {})
    keep["timings"] = {k: timings[k] for k in ("groups", "group_total_s", "post_per_keyframe_s", "total_s")
                       if k in timings}  # fmt: skip
    return keep


def write_summary(run_folder: str | Path, script: str, summary: str | Path, data_root: str | None, repo: Path) -> Path:
    """Copy a finished run's result (and run.json) from its folder into the summary folder, compacted."""
    run_folder, summary = Path(run_folder), Path(summary)
    name = "report.json" if script == "train" else "label_eval.json"
    result = read_json(run_folder / name)
    if script == "labels":
        result = label_summary(result)
    roots = _roots(data_root, repo)
    _write(summary / f"{name}.gz", _compact(result, roots))
    if (run_folder / "run.json").is_file():
        _write(summary / "run.json", _compact(read_json(run_folder / "run.json"), roots))
    return summary


def summary_size(folder: str | Path) -> int:
    """Bytes of every file under a summaries folder (they travel with each GPU call's working tree)."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def read_run_record(folder: str | Path) -> dict:
    """A summary's or run folder's run.json ({} when absent)."""
    path = Path(folder) / "run.json"
    if not path.is_file():
        return {}
    d = read_json(path)
    if not isinstance(d, dict):
        raise DataError(f"{path}: a run record must be a JSON object")
    return d
