"""The pseudo-label store: one folder of per-keyframe pseudo-labels made by one label config.

Layout of a store folder::

    index.json        written last: {"version", "config_hash", "grid", "samples": {token: {"coverage", "file"}},
                      "provenance": what the store was built from (mapping.data.provenance; absent in older stores)}
    <token>.npz       one keyframe's PseudoLabel (mapping.labels.post):
                        classes (M,) int64 MapClass (CENTERLINE_CLASS in a centerline store,
                        mapping.labels.centerline), lengths (M,) int64 points per element,
                        points (sum lengths, 2) float64 ego-frame metres (x forward, y left),
                        mask (H, W) bool observed on the grid of index.json (pseudo_label_grid(), 1200 x 600,
                        rows along -x, columns along -y as mapping.conventions), coverage () float64

Every file is written atomically (temp file + rename, mapping.data.io). Per-sample files
may be written in any order, by several processes; `write_index` marks the store complete
and `LabelStore.open` refuses a folder without one, so an interrupted labelling run
resumes with `written_tokens`. Readers raise DataError naming the file and the field;
`LabelStore.check_data` refuses a store built from other data than the run reads.
"""

from __future__ import annotations

import io
import re
import zipfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapping.conventions import ELEMENT_CLASS_NAMES, BevGrid, pseudo_label_grid
from mapping.data.io import DataError, atomic_write_bytes, atomic_write_json, read_json
from mapping.data.provenance import Provenance, ProvenanceError, check_data, optional
from mapping.data.records import MapElement, VectorMap
from mapping.labels.post import PseudoLabel

STORE_VERSION = 1
_TOKEN = re.compile(r"^[A-Za-z0-9_.\-]+$")  # tokens become file names


def _file_name(token: str) -> str:
    if not isinstance(token, str) or not _TOKEN.match(token) or token.startswith("."):
        raise ValueError(f"token must be a file-name-safe string ([A-Za-z0-9_.-], no leading dot), got {token!r}")
    return f"{token}.npz"


def _grid_json(grid: BevGrid) -> dict:
    return {"x_range": list(grid.x_range), "y_range": list(grid.y_range), "resolution": grid.resolution}


def write_label(root: str | Path, token: str, label: PseudoLabel, grid: BevGrid | None = None) -> Path:
    """Write one keyframe's pseudo-label as <root>/<token>.npz (atomic); returns the path."""
    grid = pseudo_label_grid() if grid is None else grid
    if not isinstance(label, PseudoLabel):
        raise TypeError(f"label must be a PseudoLabel, got {type(label).__name__}")
    mask = label.mask
    if not isinstance(mask, np.ndarray) or mask.dtype != bool or mask.shape != grid.shape:
        got = (getattr(mask, "shape", None), getattr(mask, "dtype", type(mask).__name__))
        raise ValueError(f"label.mask of {token!r} must be a bool array of shape {grid.shape}, got {got}")
    if not 0.0 <= float(label.coverage) <= 1.0:
        raise ValueError(f"label.coverage of {token!r} must be in [0, 1], got {label.coverage}")
    elements = label.vectors.elements
    points = [np.asarray(e.points, dtype=np.float64) for e in elements]
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        classes=np.array([int(e.cls) for e in elements], dtype=np.int64),
        lengths=np.array([len(p) for p in points], dtype=np.int64),
        points=np.concatenate(points) if points else np.zeros((0, 2)),
        mask=mask,
        coverage=np.float64(label.coverage),
    )
    path = Path(root) / _file_name(token)
    atomic_write_bytes(path, buf.getvalue())
    return path


def written_tokens(root: str | Path) -> set[str]:
    """Tokens that already have a label file (complete: files only appear by rename)."""
    root = Path(root)
    return {p.stem for p in root.glob("*.npz")} if root.is_dir() else set()


def _valid_coverage(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and 0.0 <= value <= 1.0  # NaN fails


def write_index(root: str | Path, config_hash: str, coverage: Mapping[str, float], grid: BevGrid | None = None,
                provenance: Provenance | None = None) -> None:
    """Write index.json last, marking the store complete; every token must have its label file and a coverage
    in [0, 1]. provenance: what the store was built from (mapping.data.provenance)."""
    root = Path(root)
    grid = pseudo_label_grid() if grid is None else grid
    missing = sorted(t for t in coverage if not (root / _file_name(t)).is_file())
    if missing:
        raise ValueError(f"{root}: no label file for {len(missing)} indexed tokens, e.g. {missing[:3]}")
    bad = sorted(t for t, c in coverage.items() if not _valid_coverage(float(c)))
    if bad:
        raise ValueError(f"{root}: coverage of {len(bad)} tokens is not in [0, 1] (NaN?), e.g. "
                         f"{[(t, coverage[t]) for t in bad[:3]]}")
    samples = {t: {"coverage": float(c), "file": _file_name(t)} for t, c in sorted(coverage.items())}
    index = {"version": STORE_VERSION, "config_hash": str(config_hash), "grid": _grid_json(grid), "samples": samples}
    if provenance is not None:
        index["provenance"] = provenance.to_json()
    atomic_write_json(root / "index.json", index)


def write_label_store(root: str | Path, config_hash: str, labels: Mapping[str, PseudoLabel],
                      provenance: Provenance | None = None) -> "LabelStore":
    """Write every label, then the index; returns the opened store."""
    for token, label in labels.items():
        write_label(root, token, label)
    write_index(root, config_hash, {t: float(label.coverage) for t, label in labels.items()}, provenance=provenance)
    return LabelStore.open(root)


def _array(data: Mapping, key: str, where: str, dtype: type, ndim: int) -> np.ndarray:
    if key not in data:
        raise DataError(f"{where}: missing field {key!r}")
    arr = np.asarray(data[key])
    if arr.ndim != ndim or not np.can_cast(arr.dtype, dtype, casting="same_kind"):
        want = f"a {ndim}-d {np.dtype(dtype).name} array"
        raise DataError(f"{where}: field {key!r} must be {want}, got {arr.shape} {arr.dtype}")
    return arr.astype(dtype, copy=False)


def read_label(path: str | Path, grid: BevGrid | None = None) -> PseudoLabel:
    """Read a <token>.npz written by write_label, validating every field."""
    path = Path(path)
    grid = pseudo_label_grid() if grid is None else grid
    where = str(path)
    if not path.is_file():
        raise DataError(f"{where}: label file not found")
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:  # BadZipFile: a truncated or garbled archive
        raise DataError(f"{where}: not a readable .npz, truncated or corrupt ({type(e).__name__}: {e})") from e
    classes = _array(data, "classes", where, np.int64, 1)
    lengths = _array(data, "lengths", where, np.int64, 1)
    points = _array(data, "points", where, np.float64, 2)
    mask = _array(data, "mask", where, np.bool_, 2)
    coverage = float(_array(data, "coverage", where, np.float64, 0))
    if len(lengths) != len(classes):
        raise DataError(f"{where}: fields 'classes' ({len(classes)}) and 'lengths' ({len(lengths)}) differ in length")
    if points.shape[1:] != (2,) or int(lengths.sum()) != len(points) or (lengths < 2).any():
        total = int(lengths.sum())
        raise DataError(f"{where}: field 'points' {points.shape} does not hold 'lengths' (each >= 2, sum {total})")
    if len(classes) and (classes.min() < 0 or classes.max() >= len(ELEMENT_CLASS_NAMES)):
        got = sorted(set(classes.tolist()))
        raise DataError(f"{where}: field 'classes' must lie in 0..{len(ELEMENT_CLASS_NAMES) - 1}, got {got}")
    if not np.isfinite(points).all():
        raise DataError(f"{where}: field 'points' has non-finite values")
    if mask.shape != grid.shape:
        raise DataError(f"{where}: field 'mask' must have the grid's shape {grid.shape}, got {mask.shape}")
    if not _valid_coverage(coverage):
        raise DataError(f"{where}: field 'coverage' must be in [0, 1], got {coverage}")
    pieces = np.split(points, np.cumsum(lengths)[:-1]) if len(lengths) else []
    vectors = VectorMap(tuple(MapElement(int(c), p.copy()) for c, p in zip(classes, pieces)))
    return PseudoLabel(vectors=vectors, mask=mask, coverage=coverage)


@dataclass(frozen=True)
class LabelStore:
    """Read access to a complete pseudo-label store folder."""

    root: Path
    config_hash: str
    grid: BevGrid
    coverage: Mapping[str, float]  # token -> BEV coverage of its label
    provenance: Provenance | None = None  # what it was built from; None: a store written before records existed

    @staticmethod
    def open(root: str | Path) -> "LabelStore":
        root = Path(root)
        path = root / "index.json"
        where = str(path)
        if not path.is_file():
            raise DataError(f"{where}: no label store index (not a label store, or its labelling run did not finish)")
        d = read_json(path)
        for key in ("version", "config_hash", "grid", "samples"):
            if not isinstance(d, dict) or key not in d:
                raise DataError(f"{where}: missing field {key!r}")
        if d["version"] != STORE_VERSION:
            raise DataError(f"{where}: field 'version' is {d['version']!r}, expected {STORE_VERSION}")
        try:
            g = d["grid"]
            grid = BevGrid(tuple(g["x_range"]), tuple(g["y_range"]), float(g["resolution"]))
        except (KeyError, TypeError, ValueError) as e:
            raise DataError(f"{where}: field 'grid' is not a BEV grid ({e})") from e
        if not isinstance(d["samples"], dict):
            raise DataError(f"{where}: field 'samples' must be an object of token -> entry")
        coverage = {}
        for token, entry in d["samples"].items():
            value = entry.get("coverage") if isinstance(entry, dict) else None
            if not _valid_coverage(value):  # missing, not a number, NaN or outside [0, 1]
                raise DataError(f"{where}: field 'samples.{token}.coverage' must be a number in [0, 1], got {value!r}")
            if not _TOKEN.match(str(token)) or str(token).startswith("."):  # tokens name files in the folder
                raise DataError(f"{where}: field 'samples' has token {token!r}, not file-name-safe ([A-Za-z0-9_.-])")
            coverage[str(token)] = float(value)
        return LabelStore(root, str(d["config_hash"]), grid, coverage, optional(d, where))

    def check_data(self, expected: Provenance, what: str = "label store") -> None:
        """ProvenanceError unless this store was built from the data `expected` names.

        A store written before provenance records must sit where the pipeline puts the stores of that data,
        <data_root>/labels/<data name>/ (its folder names its data).
        """
        where = f"{what} {self.root}"
        if self.provenance is not None:
            check_data(self.provenance, expected, where)
        elif self.root.parent.name != expected.data:
            raise ProvenanceError(
                f"{where}: records no provenance (written before stores recorded their data) and its folder does "
                f"not name this run's data {expected.data} (data hash {expected.data_hash}); rebuild it "
                "(scripts/make_pseudolabels.py) or use the store under <data_root>/labels/" + expected.data
            )

    @property
    def tokens(self) -> tuple[str, ...]:
        return tuple(sorted(self.coverage))

    def __contains__(self, token: object) -> bool:
        return token in self.coverage

    def tokens_with_coverage(self, min_coverage: float, tokens: Iterable[str] | None = None) -> tuple[str, ...]:
        """Tokens (of `tokens`, default all) whose coverage is >= min_coverage (the tau_m filter)."""
        pool = self.tokens if tokens is None else tokens
        return tuple(t for t in pool if t in self.coverage and self.coverage[t] >= min_coverage)

    def read(self, token: str) -> PseudoLabel:
        if token not in self.coverage:
            raise KeyError(f"label store {self.root} has no label for sample {token!r}")
        label = read_label(self.root / _file_name(token), self.grid)
        if abs(label.coverage - self.coverage[token]) > 1e-9:
            raise DataError(
                f"{self.root / _file_name(token)}: field 'coverage' {label.coverage} differs from index.json's "
                f"{self.coverage[token]} (file replaced after indexing?)"
            )
        return label
