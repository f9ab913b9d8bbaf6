"""Files the evaluator reads and writes.

Predictions and ground truth are JSON objects keyed by sample token:

    {"<token>": [{"cls": 0, "points": [[x, y], ...], "score": 0.93}, ...], ...}

- cls: int map class (0 divider, 1 ped_crossing, 2 boundary).
- points: at least 2 [x, y] pairs, ego frame of the sample's keyframe, metres
  (x forward, y left); ped crossings as closed rings (first == last).
- score: float confidence, required in prediction files; ignored in GT files.
Other keys are ignored. A sample with no elements is an empty list.

A token named twice in one file is an error (json would keep the last copy silently).

Observed-area masks are one .npz file holding one (H, W) bool array per token (the
array's name is the token), over the BEV range in mapping.conventions' raster
orientation; the resolution follows from the shape (e.g. 1200 x 600 -> 5 cm).

Provenance (mapping.data.provenance: which data the file was made from): a mask archive
may hold it as a `__provenance__` entry (a JSON string), a JSON file in
`<file>.provenance.json` beside it; the writers here take `provenance=`, and
`check_same_data` refuses inputs that record different data.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from mapping.conventions import MAP_CLASS_NAMES
from mapping.data.io import DataError, atomic_file, atomic_write_bytes
from mapping.data.provenance import Provenance
from mapping.data.records import MapElement, VectorMap
from mapping.eval.chamfer_ap import ScoredElement
from mapping.geometry import BevMask, grid_for_mask


class EvalInputError(ValueError):
    """A malformed evaluator input; the message names the file, token, index and field."""


PROVENANCE_ENTRY = "__provenance__"  # the mask archive entry holding its provenance record (JSON)


class _DuplicateKeys:
    """json object_pairs_hook noting repeated keys; objects are closed inner first, so the last call is the top."""

    def __init__(self):
        self.last: list[str] = []  # repeated keys of the object closed last
        self.inner: str | None = None  # a repeated key of an inner object (an element)

    def __call__(self, pairs: list) -> dict:
        if self.last and self.inner is None:
            self.inner = self.last[0]
        seen: set = set()
        self.last = [k for k, _ in pairs if k in seen or seen.add(k)]
        return dict(pairs)


def _read_json(path: Path) -> dict:
    hook = _DuplicateKeys()
    try:
        with open(path) as f:
            data = json.load(f, object_pairs_hook=hook)
    except FileNotFoundError:
        raise EvalInputError(f"{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise EvalInputError(f"{path}: not valid JSON ({e})") from None
    if isinstance(data, dict) and hook.last:
        raise EvalInputError(f"{path}: sample token {hook.last[0]!r} appears more than once (json would keep only "
                             "its last list of elements; name each token once)")
    if hook.inner is not None:
        raise EvalInputError(f"{path}: an element names field {hook.inner!r} twice")
    if not isinstance(data, dict):
        raise EvalInputError(f"{path}: top level must be an object {{token: [elements]}}, got {type(data).__name__}")
    return data


def _parse_element(path: Path, token: str, i: int, item, need_score: bool) -> tuple[int, np.ndarray, float]:
    where = f"{path}: sample {token!r} element {i}"
    if not isinstance(item, dict):
        raise EvalInputError(f"{where}: must be an object with cls/points{'/score' if need_score else ''}")
    for key in ("cls", "points") + (("score",) if need_score else ()):
        if key not in item:
            raise EvalInputError(f"{where}: missing field {key!r}")
    cls = item["cls"]
    if isinstance(cls, bool) or not isinstance(cls, int) or not 0 <= cls < len(MAP_CLASS_NAMES):
        raise EvalInputError(f"{where}: field 'cls' must be an int in [0, {len(MAP_CLASS_NAMES)}), got {cls!r}")
    try:
        pts = np.asarray(item["points"], dtype=np.float64)
    except (TypeError, ValueError):
        raise EvalInputError(f"{where}: field 'points' must be a list of [x, y] numbers") from None
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
        raise EvalInputError(f"{where}: field 'points' must hold >= 2 [x, y] pairs, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise EvalInputError(f"{where}: field 'points' contains non-finite values")
    score = 1.0
    if need_score:
        score = item["score"]
        if isinstance(score, bool) or not isinstance(score, (int, float)) or not np.isfinite(score):
            raise EvalInputError(f"{where}: field 'score' must be a finite number, got {score!r}")
    return cls, pts, float(score)


def _parse(path: Path, need_score: bool):
    data = _read_json(path)
    for token, items in data.items():
        if not isinstance(items, list):
            raise EvalInputError(f"{path}: sample {token!r} must map to a list of elements, got {type(items).__name__}")
        yield token, [_parse_element(path, token, i, item, need_score) for i, item in enumerate(items)]


def load_predictions(path: str | os.PathLike) -> dict[str, tuple[ScoredElement, ...]]:
    path = Path(path)
    return {t: tuple(ScoredElement(c, p, s) for c, p, s in els) for t, els in _parse(path, True)}


def load_ground_truth(path: str | os.PathLike) -> dict[str, VectorMap]:
    path = Path(path)
    return {t: VectorMap(tuple(MapElement(c, p) for c, p, _ in els)) for t, els in _parse(path, False)}


def load_masks(path: str | os.PathLike) -> dict[str, BevMask]:
    path = Path(path)
    try:
        archive = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise EvalInputError(f"{path}: file not found") from None
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:  # BadZipFile: a truncated or garbled archive
        raise EvalInputError(f"{path}: not a readable .npz archive ({type(e).__name__}: {e})") from None
    if not hasattr(archive, "files"):  # a single .npy array
        raise EvalInputError(f"{path}: not an .npz archive of one mask per token (a single array)")
    out = {}
    with archive:
        for token in archive.files:
            if token == PROVENANCE_ENTRY:
                continue
            try:
                arr = archive[token]
            except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
                raise EvalInputError(f"{path}: mask {token!r} is not readable ({type(e).__name__}: {e})") from None
            if arr.ndim != 2 or arr.dtype != bool:
                raise EvalInputError(f"{path}: mask {token!r} must be a 2-D bool array, got {arr.dtype} {arr.shape}")
            try:
                out[token] = BevMask(arr, grid_for_mask(arr.shape))
            except ValueError as e:
                raise EvalInputError(f"{path}: mask {token!r}: {e}") from None
    return out


def _sidecar(path: str | os.PathLike) -> Path:
    return Path(f"{path}.provenance.json")


def _save_json(path: str | os.PathLike, data: dict, provenance: Provenance | None) -> None:
    if provenance is not None:  # the sidecar first: a file with a stale sidecar never appears
        atomic_write_bytes(_sidecar(path), json.dumps(provenance.to_json()).encode())
    else:
        _sidecar(path).unlink(missing_ok=True)
    atomic_write_bytes(path, json.dumps(data).encode())


def save_predictions(path: str | os.PathLike, predictions: Mapping[str, Sequence[ScoredElement]],
                     provenance: Provenance | None = None) -> None:
    data = {
        t: [{"cls": int(e.cls), "points": e.points.tolist(), "score": float(e.score)} for e in els]
        for t, els in predictions.items()
    }
    _save_json(path, data, provenance)


def save_ground_truth(path: str | os.PathLike, ground_truth: Mapping[str, VectorMap],
                      provenance: Provenance | None = None) -> None:
    data = {
        t: [{"cls": int(e.cls), "points": e.points.tolist()} for e in vm.elements] for t, vm in ground_truth.items()
    }
    _save_json(path, data, provenance)


def save_masks(path: str | os.PathLike, masks: Mapping[str, BevMask | np.ndarray],
               provenance: Provenance | None = None) -> None:
    arrays = {t: np.asarray(m.mask if isinstance(m, BevMask) else m, dtype=bool) for t, m in masks.items()}
    if PROVENANCE_ENTRY in arrays:
        raise ValueError(f"masks: {PROVENANCE_ENTRY!r} is reserved for the provenance record, not a token")
    if provenance is not None:
        arrays[PROVENANCE_ENTRY] = np.array(json.dumps(provenance.to_json()))  # a unicode array: no pickle needed
    with atomic_file(path) as f:  # a file object: savez adds no ".npz" to the name
        np.savez_compressed(f, **arrays)


def read_provenance(path: str | os.PathLike) -> Provenance | None:
    """The provenance an evaluator input records (a mask archive's entry, a JSON file's sidecar), or None."""
    path = Path(path)
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as archive:
                if PROVENANCE_ENTRY not in archive.files:
                    return None
                record = json.loads(str(archive[PROVENANCE_ENTRY]))
        elif _sidecar(path).is_file():
            record = json.loads(_sidecar(path).read_text())
        else:
            return None
        return Provenance.from_json(record, str(path))
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, DataError) as e:
        raise EvalInputError(f"{path}: provenance record is not readable ({type(e).__name__}: {e})") from None


def check_same_data(paths: Sequence[str | os.PathLike | None]) -> None:
    """EvalInputError (naming both files and hashes) when two evaluator inputs record different data."""
    recorded = [(Path(p), r) for p in paths if p is not None and (r := read_provenance(p)) is not None]
    for path, record in recorded[1:]:
        first_path, first = recorded[0]
        if record.data_hash != first.data_hash:
            raise EvalInputError(f"{path}: made from {record.data} (data hash {record.data_hash}), but {first_path} "
                                 f"from {first.data} (data hash {first.data_hash}): inputs of different data")


def write_results(json_path: str | os.PathLike, results: Mapping[str, dict], md_path=None, markdown: str = "") -> None:
    """The evaluator's outputs: {mode: result dict} as JSON, and the markdown table."""
    atomic_write_bytes(json_path, (json.dumps(results, indent=2) + "\n").encode())
    if md_path is not None:
        atomic_write_bytes(md_path, markdown.encode())
