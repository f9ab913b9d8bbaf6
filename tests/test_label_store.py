"""Pseudo-label store: round trip, completeness marker, coverage filter, errors naming file and field."""

from __future__ import annotations

import io

import numpy as np
import pytest

from mapping.conventions import pseudo_label_grid
from mapping.data.io import DataError, atomic_write_bytes, read_json
from mapping.data.records import MapElement, VectorMap
from mapping.labels.post import PseudoLabel
from mapping.labels.store import LabelStore, read_label, write_index, write_label, write_label_store, written_tokens


def _label(rng, coverage_rows: int) -> PseudoLabel:
    mask = np.zeros(pseudo_label_grid().shape, bool)
    mask[:coverage_rows] = True
    vmap = VectorMap(
        (
            MapElement(0, rng.uniform(-10, 10, (7, 2))),
            MapElement(1, np.array([[1.0, 1.0], [2.0, 1.0], [2.0, 2.0], [1.0, 1.0]])),
            MapElement(2, rng.uniform(-10, 10, (2, 2))),
        )
    )
    return PseudoLabel(vmap, mask, float(mask.mean()))


def test_round_trip_and_filter(tmp_path, rng):
    labels = {"a": _label(rng, 900), "b": _label(rng, 300), "c": _label(rng, 600)}
    store = write_label_store(tmp_path / "s", "abc123", labels)
    assert store.config_hash == "abc123" and store.tokens == ("a", "b", "c") and "b" in store
    assert store.tokens_with_coverage(0.5) == ("a", "c")
    assert store.tokens_with_coverage(0.5, ["c", "b", "zz"]) == ("c",)
    for token, label in labels.items():
        got = store.read(token)
        assert got.coverage == label.coverage and np.array_equal(got.mask, label.mask)
        assert [int(e.cls) for e in got.vectors.elements] == [0, 1, 2]
        for e, f in zip(got.vectors.elements, label.vectors.elements):
            np.testing.assert_array_equal(e.points, f.points)  # float64 kept exactly
    index = read_json(tmp_path / "s" / "index.json")
    assert index["grid"]["resolution"] == 0.05 and index["samples"]["b"]["file"] == "b.npz"
    with pytest.raises(KeyError, match="no label for sample 'zz'"):
        store.read("zz")


def test_incomplete_store_and_resume(tmp_path, rng):
    write_label(tmp_path, "a", _label(rng, 10))
    assert written_tokens(tmp_path) == {"a"}
    with pytest.raises(DataError, match="index.json: no label store index"):
        LabelStore.open(tmp_path)
    with pytest.raises(ValueError, match="no label file for 1 indexed tokens"):
        write_index(tmp_path, "h", {"a": 0.1, "b": 0.2})
    write_index(tmp_path, "h", {"a": _label(rng, 10).coverage})
    assert LabelStore.open(tmp_path).tokens == ("a",)


def test_errors_name_file_and_field(tmp_path, rng):
    label = _label(rng, 100)
    with pytest.raises(ValueError, match="file-name-safe"):
        write_label(tmp_path, "../x", label)
    with pytest.raises(ValueError, match=r"mask of 'a' must be a bool array of shape \(1200, 600\)"):
        write_label(tmp_path, "a", PseudoLabel(label.vectors, label.mask[:10], 0.1))
    store = write_label_store(tmp_path / "s", "h", {"a": label})
    buf = io.BytesIO()
    np.savez(buf, classes=np.zeros(1, np.int64), lengths=np.array([2]), points=np.zeros((2, 2)), coverage=np.float64(0.1))
    atomic_write_bytes(tmp_path / "s" / "a.npz", buf.getvalue())
    with pytest.raises(DataError, match=r"a\.npz: missing field 'mask'"):
        store.read("a")
    buf = io.BytesIO()
    np.savez(buf, classes=np.zeros(1, np.int64), lengths=np.array([3]), points=np.zeros((2, 2)),
             mask=label.mask, coverage=np.float64(label.coverage))  # fmt: skip
    atomic_write_bytes(tmp_path / "s" / "a.npz", buf.getvalue())
    with pytest.raises(DataError, match=r"a\.npz: field 'points'"):
        read_label(tmp_path / "s" / "a.npz")
    write_label(tmp_path / "s", "a", _label(rng, 500))  # replaced after indexing
    with pytest.raises(DataError, match="differs from index.json"):
        store.read("a")
    (tmp_path / "s" / "index.json").write_text('{"version": 1, "config_hash": "h", "grid": {}, "samples": {}}')
    with pytest.raises(DataError, match="field 'grid'"):
        LabelStore.open(tmp_path / "s")


def test_atomic_writes_get_the_umask_mode_not_the_temporary_one(tmp_path, rng):
    """mkstemp / mkdtemp make 0600 / 0700 entries; what is renamed into place must read like open()'s."""
    import os  # noqa: PLC0415

    from mapping.data.io import atomic_directory, atomic_write_json, write_array  # noqa: PLC0415
    from mapping.eval.io import save_masks  # noqa: PLC0415

    mask = os.umask(0o022)
    os.umask(mask)
    atomic_write_json(tmp_path / "a.json", {"x": 1})
    write_array(tmp_path / "b.npy", np.zeros(3))
    save_masks(tmp_path / "m.npz", {"t": np.ones((4, 2), bool)})
    with atomic_directory(tmp_path / "d") as d:
        (d / "f.txt").write_text("x")
    for name in ("a.json", "b.npy", "m.npz"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o666 & ~mask, name
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o777 & ~mask
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.npy", "d", "m.npz"]  # no temporaries left
    assert np.load(tmp_path / "m.npz")["t"].all()
