"""Provenance: every store and cache records what it was built from; readers refuse a mismatch naming both hashes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from engine.recon.config import ReconConfig
from mapping.data.io import DataError, atomic_write_json, config_hash, read_json
from mapping.data.provenance import Provenance, ProvenanceError, check
from mapping.data.records import VectorMap
from mapping.data.store import WorldStore
from mapping.labels.post import PostConfig
from mapping.labels.store import LabelStore
from mapping.semantics.segmenters import SegmenterConfig
from mapping.train.config import DataConfig, LABEL_STORE_AUTO
from mapping.train.run import pseudo_label_store
from tests._train_fixtures import write_tiny_labels, write_tiny_world

SEG = SegmenterConfig()
RECON = ReconConfig(splits=("train",))


def simulated_style(root: Path, name: str, seed: int) -> WorldStore:
    """A tiny hand-written world stamped as the simulator stamps its worlds: world.json's config and hash, and a
    folder named <name>-<hash>."""
    tmp = write_tiny_world(root / f"{name}-tmp", seed=seed)
    meta = read_json(tmp / "world.json")
    config = {"seed": seed}
    digest = config_hash({"sim_version": 2, "world": config})
    atomic_write_json(tmp / "world.json", {**meta, "sim_version": 2, "hash": digest, "config": config})
    final = root / f"{name}-{digest}"
    tmp.rename(final)
    return WorldStore.open(final)


def test_record_round_trip_and_check_names_both_hashes():
    a = Provenance("labels", "w-1", "aaa", {"post": "p1", "recon": "r"})
    assert Provenance.from_json(json.loads(json.dumps(a.to_json())), "x") == a and a.inputs[0] == ("post", "p1")
    b = Provenance("labels", "w-1", "aaa", {"post": "p2", "recon": "r"})
    with pytest.raises(ProvenanceError, match=rf"here: .*record {a.digest}, expected {b.digest}; post: p1 vs p2"):
        check(a, b, "here")
    c = Provenance("labels", "w-2", "bbb")
    with pytest.raises(ProvenanceError, match=r"from w-1 \(data hash aaa\), but this run reads w-2 \(data hash bbb"):
        check(a, c, "here")
    with pytest.raises(DataError, match="x: field 'provenance' has no 'data_hash'"):
        Provenance.from_json({"version": 1, "kind": "k", "data": "d"}, "x")


def test_world_folder_name_hash_and_config_must_agree(tmp_path):
    world = simulated_style(tmp_path, "tiny", 0)
    assert world.provenance.data_hash == world.root.name.rsplit("-", 1)[-1]
    renamed = world.root.with_name("tiny-0123456789ab")
    shutil.copytree(world.root, renamed)
    with pytest.raises(ProvenanceError, match=r"folder name says world hash 0123456789ab, its world.json records"):
        WorldStore.open(renamed)
    meta = read_json(world.root / "world.json")
    atomic_write_json(renamed / "world.json", {**meta, "config": {"seed": 5}})
    with pytest.raises(DataError, match=rf"world.json: field 'config' hashes to \w+, field 'hash' says {meta['hash']}"):
        WorldStore.open(renamed)


def test_hand_written_worlds_differ_by_content(tmp_path):
    a = WorldStore.open(write_tiny_world(tmp_path / "a" / "world", seed=0))
    b = WorldStore.open(write_tiny_world(tmp_path / "b" / "world", keyframes=3, seed=0))
    again = WorldStore.open(write_tiny_world(tmp_path / "c" / "world", seed=0))
    assert a.name == b.name and a.provenance.data_hash != b.provenance.data_hash
    assert again.provenance == a.provenance  # the same content: the same identity


def _labelled(tmp_path: Path, world: WorldStore, folder: Path) -> LabelStore:
    tokens = [s.token for s in world.samples("train")]
    write_tiny_labels(folder, tokens, [0.5] * len(tokens))
    index = read_json(folder / "index.json")
    record = world.provenance.derived("labels", post="x")
    atomic_write_json(folder / "index.json", {**index, "provenance": record.to_json()})
    return LabelStore.open(folder)


def test_a_label_store_of_another_world_is_refused(tmp_path):
    a, b = simulated_style(tmp_path, "tiny", 0), simulated_style(tmp_path, "tiny", 1)
    labels = _labelled(tmp_path, a, tmp_path / "store")
    data = DataConfig(targets="pseudo", label_store=str(labels.root))
    assert pseudo_label_store(a, data, None, None, None, None).root == labels.root
    ha, hb = a.provenance.data_hash, b.provenance.data_hash
    with pytest.raises(DataError, match=rf"data.label_store='{labels.root}': .*built from {a.name} \(data hash {ha}\)"
                                        rf", but this run reads {b.name} \(data hash {hb}\)"):
        pseudo_label_store(b, data, None, None, None, None)


def test_a_store_without_provenance_must_sit_under_its_worlds_folder(tmp_path):
    world = WorldStore.open(write_tiny_world(tmp_path / "world"))
    tokens = [s.token for s in world.samples("train")]
    elsewhere = write_tiny_labels(tmp_path / "old_store", tokens, [0.5] * len(tokens))  # no provenance record
    with pytest.raises(DataError, match=rf"old_store: records no provenance .*does not name this run's data world"):
        pseudo_label_store(world, DataConfig(targets="pseudo", label_store=str(elsewhere)), None, None, None, None)
    placed = tmp_path / "labels" / world.name / "single_trip-0"
    shutil.copytree(elsewhere, placed)
    data = DataConfig(targets="pseudo", label_store=str(placed))
    assert pseudo_label_store(world, data, None, None, None, None).provenance is None  # accepted as before


def test_the_pipelines_store_is_checked_when_reused(tmp_path):
    from mapping.labels.pipeline import label_store_location, make_pseudolabels

    world = WorldStore.open(write_tiny_world(tmp_path / "world"))
    post = PostConfig()
    root, record = label_store_location(world, RECON, SEG, post, tmp_path)
    assert record.data_hash == world.provenance.data_hash and dict(record.inputs)["groups"]
    tokens = [s.token for s in world.samples("train")]
    write_tiny_labels(root, tokens, [0.5] * len(tokens))
    other = Provenance(record.kind, record.data, record.data_hash, {**dict(record.inputs), "post": "edited"})
    atomic_write_json(root / "index.json", {**read_json(root / "index.json"), "provenance": other.to_json()})
    with pytest.raises(ProvenanceError, match=rf"store {root}: .*record {other.digest}, expected {record.digest}"):
        make_pseudolabels(world, RECON, SEG, post, tmp_path, progress=False)
    data = DataConfig(targets="pseudo", label_store=LABEL_STORE_AUTO)
    with pytest.raises(ProvenanceError, match=f"expected {record.digest}"):
        pseudo_label_store(world, data, RECON, SEG, post, tmp_path)
    atomic_write_json(root / "index.json", {**read_json(root / "index.json"), "provenance": record.to_json()})
    assert make_pseudolabels(world, RECON, SEG, post, tmp_path, progress=False).provenance == record


def test_segmentation_cache_records_and_checks_its_world(tmp_path):
    from mapping.labels.segment_cache import PROVENANCE_FILE, segment_trip

    a = WorldStore.open(write_tiny_world(tmp_path / "a" / "world"))
    b = WorldStore.open(write_tiny_world(tmp_path / "b" / "world", keyframes=3))  # same name, other content
    trip = a.trips("train")[0]
    folder = segment_trip(a, trip, SEG, RECON, tmp_path / "data")
    record = Provenance.from_json(read_json(folder / PROVENANCE_FILE), "x")
    assert record.kind == "segmentation" and record.data_hash == a.provenance.data_hash
    assert segment_trip(a, trip, SEG, RECON, tmp_path / "data") == folder  # reused
    with pytest.raises(ProvenanceError, match=rf"segmentations {folder}: built from world \(data hash "
                                              rf"{a.provenance.data_hash}\), but this run reads world \(data hash "
                                              rf"{b.provenance.data_hash}\)"):
        segment_trip(b, b.trips("train")[0], SEG, RECON, tmp_path / "data")


def test_reconstruction_cache_records_are_checked(tmp_path):
    """A stored field / render of another world under the same key is refused, not reused."""
    from mapping.labels import reconstruct as rc

    a = WorldStore.open(write_tiny_world(tmp_path / "a" / "world"))
    b = WorldStore.open(write_tiny_world(tmp_path / "b" / "world", keyframes=3))
    group = rc.plan_groups(a, RECON)[0]
    grid, pad = rc.bev_grid(RECON)
    settings = rc.render_settings(RECON, grid, pad)
    name = f"bev-{config_hash(settings.to_json(), 8)}"
    out = rc.recon_root(a, RECON, SEG, tmp_path) / group.name
    field = a.provenance.derived("reconstruction", cache=out.parent.name, group=group.name, trips=list(group.trips),
                                 poses="recorded")
    render = field.derived("bev", reconstruction=field.digest, render=name)
    stats = {"steps": 1, "seconds": 1.0, "it_per_s": 1.0, "losses": {}}
    atomic_write_json(out / "field.json", {"version": 2, "group": group.name, "location": group.location,
                                           "trips": list(group.trips), "poses": "recorded", "origin": [0.0] * 3,
                                           "field": "field.pt", "stats": stats, "provenance": field.to_json()})
    atomic_write_json(out / name / "index.json", {"version": 2, "name": name, "settings": settings.to_json(),
                                                  "keyframes": {}, "stats": {}, "provenance": render.to_json()})
    assert rc.reconstruct_group(a, group, RECON, SEG, tmp_path).root == out  # the records match: reused
    with pytest.raises(ProvenanceError, match=rf"field.json: built from world \(data hash {a.provenance.data_hash}"):
        rc.reconstruct_group(b, rc.plan_groups(b, RECON)[0], RECON, SEG, tmp_path)


def test_evaluator_inputs_of_different_data_are_refused(tmp_path, capsys):
    from mapping.eval.io import read_provenance, save_ground_truth, save_masks, save_predictions
    from scripts.evaluate import main

    gts = {"t": VectorMap(())}
    a, b = Provenance("world", "wa", "aaa"), Provenance("world", "wb", "bbb")
    save_ground_truth(tmp_path / "gt.json", gts, provenance=a)
    save_predictions(tmp_path / "p.json", {"t": ()}, provenance=a)
    save_masks(tmp_path / "m.npz", {"t": np.ones((4, 2), bool)}, provenance=b)
    assert read_provenance(tmp_path / "gt.json") == a and read_provenance(tmp_path / "m.npz") == b
    argv = ["--pred", str(tmp_path / "p.json"), "--gt", str(tmp_path / "gt.json"), "--out", str(tmp_path / "e")]
    assert main(argv + ["--masks", str(tmp_path / "m.npz")]) == 2
    err = capsys.readouterr().err
    assert "m.npz: made from wb (data hash bbb)" in err and "gt.json from wa (data hash aaa)" in err
    assert not list(tmp_path.glob("e.*"))
    assert main(argv) == 0  # predictions and GT agree


def test_centreline_store_of_another_world_is_refused(tmp_path):
    from mapping.train.dataset import centerline_targets

    a, b = simulated_style(tmp_path, "tiny", 0), simulated_style(tmp_path, "tiny", 1)
    labels = _labelled(tmp_path, a, tmp_path / "centerlines")
    cfg = DataConfig(targets="pseudo", label_store="x", centerlines=True, centerline_store=str(labels.root))
    assert set(centerline_targets(a, cfg, "train")) == set(labels.tokens)
    with pytest.raises(ProvenanceError, match=rf"data.centerline_store {labels.root}: built from {a.name}"):
        centerline_targets(b, cfg, "train")
