"""What travels between a report's GPU jobs: label stores as small archives, and the checkpoints runs need."""

from __future__ import annotations

import json
import tarfile

import numpy as np
import pytest
import torch

from mapping.data.io import DataError, atomic_write_json
from mapping.labels.store import LabelStore, write_label
from mapping.labels.store_archive import pack_store, unpack_store
from mapping.report.config import ReportConfig, Row, RunSpec
from mapping.report.runs import plan
from mapping.report.transfer import pack, unpack
from mapping.train.semisup import checkpoint_steps, load_pretrained_weights
from tests.test_label_store import _label


def _store(root, rng, tokens=("t0", "t1", "t2"), complete=True):
    from mapping.labels.store import write_index  # noqa: PLC0415

    labels = {t: _label(rng, 100 * (k + 1)) for k, t in enumerate(tokens)}
    for t, label in labels.items():
        write_label(root, t, label)
    atomic_write_json(root / "groups" / "g.json", {"group": "g", "coverage": {t: lab.coverage for t, lab in labels.items()}})
    if complete:
        write_index(root, "abc", {t: lab.coverage for t, lab in labels.items()})
    return labels


def test_store_archive_round_trip_is_small_and_keeps_every_label(tmp_path, rng):
    root = tmp_path / "data" / "labels" / "w" / "single_trip-abc"
    labels = _store(root, rng)
    manifest = pack_store(root, tmp_path / "s.tar.xz", relative_to=tmp_path / "data")
    assert manifest["store"] == "labels/w/single_trip-abc" and manifest["tokens"] == ["t0", "t1", "t2"]
    assert set(manifest["files"]) == {"index.json", "groups/g.json"}
    size = (tmp_path / "s.tar.xz").stat().st_size
    assert size < sum((root / f"{t}.npz").stat().st_size for t in labels)  # masks bit-packed, then xz
    back = unpack_store(tmp_path / "s.tar.xz", tmp_path / "other")
    assert back == tmp_path / "other" / "labels" / "w" / "single_trip-abc"
    store = LabelStore.open(back)  # index.json came back: complete
    for t, label in labels.items():
        got = store.read(t)
        assert np.array_equal(got.mask, label.mask) and got.coverage == label.coverage
        for a, b in zip(got.vectors.elements, label.vectors.elements):
            assert a.cls == b.cls and np.array_equal(a.points, b.points)
    assert json.loads((back / "groups" / "g.json").read_text())["group"] == "g"


def test_a_partly_built_store_unpacks_without_its_index(tmp_path, rng):
    root = tmp_path / "s"
    _store(root, rng, complete=False)
    pack_store(root, tmp_path / "p.tar.xz")
    back = unpack_store(tmp_path / "p.tar.xz", tmp_path / "o")
    assert sorted(p.name for p in back.glob("*.npz")) == ["t0.npz", "t1.npz", "t2.npz"]
    assert not (back / "index.json").exists() and (back / "groups" / "g.json").is_file()  # the pipeline resumes
    bad = tmp_path / "bad.tar.xz"
    with tarfile.open(bad, "w:xz") as tar:
        data = json.dumps({"version": 1, "store": "../escape", "tokens": [], "files": []}).encode()
        info = tarfile.TarInfo("manifest.json")
        info.size = len(data)
        import io  # noqa: PLC0415

        tar.addfile(info, io.BytesIO(data))
    with pytest.raises(DataError, match="must be a relative folder path"):
        unpack_store(bad, tmp_path / "o")
    (tmp_path / "junk.tar.xz").write_bytes(b"not an archive")
    with pytest.raises(DataError, match="not a readable label store archive"):
        unpack_store(tmp_path / "junk.tar.xz", tmp_path / "o")


def _checkpoint(path, step: int) -> None:
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters())
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "config": {"seed": 0},
                "state": {"epoch": 2, "step": step, "history": [], "evals": []}}, path)  # fmt: skip


def test_pack_carries_the_checkpoints_unfinished_runs_need(tmp_path, rng):
    data = tmp_path / "data"
    runs = {"pre": RunSpec("train"), "fine": RunSpec("train", ("train.init_from={run:pre}/checkpoints/last.pt",)),
            "cut": RunSpec("train", ("x=1",)), "done": RunSpec("train", ("x=2",))}
    cfg = ReportConfig(name="p", runs=runs, tab2=(Row("a", "fine"),))
    planned = plan(cfg, data / "report")
    _checkpoint(planned["pre"].folder / "checkpoints" / "last.pt", step=7)
    (planned["pre"].folder / "report.json").write_text("{}")
    _checkpoint(planned["cut"].folder / "checkpoints" / "last.pt", step=3)  # stopped at a deadline
    _checkpoint(planned["done"].folder / "checkpoints" / "last.pt", step=9)
    (planned["done"].folder / "report.json").write_text("{}")  # finished, nothing depends on it: not carried
    _store(data / "labels" / "w" / "multi_trip-x", rng)
    packed = pack(data, planned, tmp_path / "out")
    names = sorted(p.path.name for p in packed)
    assert names == ["labels-w-multi_trip-x.tar.xz", "runs-0.tar"]
    members = next(p for p in packed if p.path.name == "runs-0.tar").members
    pre, cut = planned["pre"].folder.relative_to(data), planned["cut"].folder.relative_to(data)
    assert set(members) == {f"{pre}/checkpoints/last.pt", f"{pre}/report.json", f"{cut}/checkpoints/last.pt"}
    # a fresh machine: everything comes back; pre's checkpoint is weights + step count only
    fresh = tmp_path / "fresh"
    restored = unpack(tmp_path / "out", fresh)
    assert "labels/w/multi_trip-x" in restored and len(restored) == 4
    slim = torch.load(fresh / pre / "checkpoints" / "last.pt", weights_only=False)
    assert set(slim) == {"model", "config", "state"} and checkpoint_steps(fresh / pre / "checkpoints" / "last.pt") == 7
    load_pretrained_weights(torch.nn.Linear(3, 2), fresh / pre / "checkpoints" / "last.pt")
    whole = torch.load(fresh / cut / "checkpoints" / "last.pt", weights_only=False)
    assert "optimizer" in whole and whole["state"]["step"] == 3  # resumes exactly
    assert LabelStore.open(fresh / "labels" / "w" / "multi_trip-x").tokens == ("t0", "t1", "t2")
    # a warm machine keeps its own (newer) files
    _checkpoint(fresh / cut / "checkpoints" / "last.pt", step=5)
    assert unpack(tmp_path / "out", fresh) == ["labels/w/multi_trip-x"]
    assert torch.load(fresh / cut / "checkpoints" / "last.pt", weights_only=False)["state"]["step"] == 5
    # archives stay under the limit a returned file may weigh
    small = pack(data, planned, tmp_path / "small", limit=4000, stores=False)
    assert len(small) == 2 and sorted(m for p in small for m in p.members) == sorted(members)
    with pytest.raises(DataError, match="does not fit one archive"):
        pack(data, planned, tmp_path / "tiny", limit=100, stores=False)
