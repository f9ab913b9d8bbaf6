"""What a report's GPU job hands to the next one: label stores and checkpoints as a few small archives.

A GPU job returns at most 8 files of at most 16 MiB, and the next job (perhaps on a fresh
machine) gets them back inside its working tree. `pack` writes into one folder:
- labels-<world>-<store>.tar.xz per label store under <data_root>/labels (complete or partly
  built; mapping.labels.store_archive: ~1 KB a keyframe);
- runs-<k>.tar (as many as it takes, each <= MAX_ARCHIVE_BYTES) with, relative to the data root,
  for every training run that an unfinished run depends on (Fig. 7's pre-training: weights and
  fine-tuning read its checkpoint), its report.json, run.json and checkpoints/last.pt reduced to
  the weights and step count (mapping.train.semisup reads no more; 3.4 MB for the tiny model
  instead of 10), and for every unfinished training run with a checkpoint, that checkpoint whole
  (it resumes exactly) and its run.json.
`unpack` puts them back under the data root, keeping every file already there (a warm machine's
own files are as new or newer). Finished runs' results travel as committed summaries instead
(mapping.report.summaries).
"""

from __future__ import annotations

import io
import tarfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from mapping.data.io import DataError, atomic_file
from mapping.labels.store_archive import pack_store, unpack_store
from mapping.report.runs import PlannedRun

MAX_ARCHIVE_BYTES = 15 * 2**20  # under the 16 MiB a file coming back from a GPU job may weigh
LABEL_PREFIX, RUNS_PREFIX = "labels-", "runs-"


@dataclass(frozen=True)
class Packed:
    path: Path
    members: tuple[str, ...]  # what it holds (store paths or data-root-relative files)
    bytes: int


def label_stores(data_root: str | Path) -> list[Path]:
    """Every label store folder under <data_root>/labels/<world>/ (complete or being built)."""
    base = Path(data_root) / "labels"
    return sorted(p for p in base.glob("*/*") if p.is_dir() and (any(p.glob("*.npz")) or (p / "groups").is_dir()))


def _weights_only(path: Path) -> bytes:
    import torch  # noqa: PLC0415

    from mapping.data.checkpoint import load_checkpoint  # noqa: PLC0415

    ckpt = load_checkpoint(path, "report transfer (a finished run's weights)")
    if not isinstance(ckpt, Mapping) or "model" not in ckpt:
        raise DataError(f"{path}: not a training checkpoint (no 'model')")
    state = ckpt.get("state") or {}
    slim = {"model": ckpt["model"], "config": ckpt.get("config") or {},
            "state": {"epoch": state.get("epoch", 0), "step": state.get("step", 0), "history": [], "evals": []}}  # fmt: skip
    buf = io.BytesIO()
    torch.save(slim, buf)
    return buf.getvalue()


def run_files(planned: Mapping[str, PlannedRun], data_root: str | Path) -> dict[str, bytes | Path]:
    """Data-root-relative path -> file (or bytes) that unfinished runs need from this machine."""
    root = Path(data_root).absolute()
    out: dict[str, bytes | Path] = {}

    def rel(p: Path) -> str | None:
        try:
            return p.absolute().relative_to(root).as_posix()
        except ValueError:
            return None  # a run folder outside the data root (an explicit report.runs.*.folder): not carried

    unfinished = [r for r in planned.values() if not r.finished]
    needed = {d for r in unfinished for d in r.referenced if planned[d].script == "train" and planned[d].local}
    for run_id in sorted(needed):
        run = planned[run_id]
        ckpt = run.folder / "checkpoints" / "last.pt"
        if rel(run.folder) is None or not ckpt.is_file():
            continue
        out[rel(ckpt)] = _weights_only(ckpt)
        for name in ("report.json", "run.json"):
            if (run.folder / name).is_file():
                out[rel(run.folder / name)] = run.folder / name
    for run in unfinished:
        ckpt = run.folder / "checkpoints" / "last.pt"
        if run.script == "train" and ckpt.is_file() and rel(run.folder) is not None:
            out[rel(ckpt)] = ckpt
            if (run.folder / "run.json").is_file():
                out[rel(run.folder / "run.json")] = run.folder / "run.json"
    return out


def _size(v: bytes | Path) -> int:
    return len(v) if isinstance(v, bytes) else v.stat().st_size


def _write_tar(path: Path, files: Mapping[str, bytes | Path]) -> None:
    with atomic_file(path) as f, tarfile.open(fileobj=f, mode="w") as tar:  # checkpoints do not compress
        for name, v in files.items():
            data = v if isinstance(v, bytes) else v.read_bytes()
            info = tarfile.TarInfo(name)
            info.size, info.mode = len(data), 0o644
            tar.addfile(info, io.BytesIO(data))


def pack(data_root: str | Path, planned: Mapping[str, PlannedRun], out_dir: str | Path,
         limit: int = MAX_ARCHIVE_BYTES, stores: bool = True) -> list[Packed]:  # fmt: skip
    """Archives of the label stores and the run files unfinished runs need, each <= limit bytes."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    packed = []
    for store in label_stores(data_root) if stores else []:
        path = out_dir / f"{LABEL_PREFIX}{store.parent.name}-{store.name}.tar.xz"
        manifest = pack_store(store, path, relative_to=data_root)
        size = path.stat().st_size
        if size > limit:
            raise DataError(f"{path}: {size / 2**20:.1f} MiB, over the {limit / 2**20:.0f} MiB a returned file may weigh")
        packed.append(Packed(path, (manifest["store"],), size))
    bins: list[dict[str, bytes | Path]] = []
    for name, v in sorted(run_files(planned, data_root).items()):
        size = _size(v)
        if size > limit:
            raise DataError(f"{name}: {size / 2**20:.1f} MiB does not fit one archive of {limit / 2**20:.0f} MiB")
        for b in bins:
            if sum(_size(x) for x in b.values()) + size <= limit:
                b[name] = v
                break
        else:
            bins.append({name: v})
    for k, files in enumerate(bins):
        path = out_dir / f"{RUNS_PREFIX}{k}.tar"
        _write_tar(path, files)
        packed.append(Packed(path, tuple(files), path.stat().st_size))
    return packed


def unpack(archive_dir: str | Path, data_root: str | Path) -> list[str]:
    """Restore every archive of `pack` found in archive_dir under data_root; returns what was written."""
    archive_dir, data_root = Path(archive_dir), Path(data_root)
    done = []
    for path in sorted(archive_dir.glob(f"{LABEL_PREFIX}*.tar.xz")):
        done.append(str(unpack_store(path, data_root).relative_to(data_root)))
    for path in sorted(archive_dir.glob(f"{RUNS_PREFIX}*.tar")):
        try:
            tar = tarfile.open(path, "r:*")
        except (tarfile.TarError, OSError) as e:
            raise DataError(f"{path}: not a readable run archive ({e})") from e
        with tar:
            for member in tar.getmembers():
                name = Path(member.name)
                if not member.isfile() or name.is_absolute() or ".." in name.parts:
                    raise DataError(f"{path}: member {member.name!r} would leave the data root")
                target = data_root / name
                if target.exists():
                    continue
                with atomic_file(target) as f:
                    f.write(tar.extractfile(member).read())
                done.append(member.name)
    return done
