"""Bad inputs at the stores and entry scripts: each ends in an error naming the file or field, leaving nothing behind.

Every case builds its input in a fresh folder, runs one reader or entry point, and checks
(1) the error type, (2) that the message names the file or field at fault, and (3) that the
folder holds exactly what it held before (no partial output, lock, temporary or stub).
"""

from __future__ import annotations

import io
import json
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from mapping.conventions import pseudo_label_grid
from mapping.data.checkpoint import CheckpointError
from mapping.data.io import DataError, read_image
from mapping.data.provenance import Provenance
from mapping.data.store import WorldStore
from mapping.labels.store import LabelStore, write_index
from mapping.train.config import DataConfig, TrainConfig
from tests._train_fixtures import write_tiny_labels, write_tiny_world
from tests.test_checkpoint_safety import bad_file, crafted

TRIP = "loc0/trip0/trip.json"
GT = "loc0/trip0/gt.json"
KF = "trip0_kf0"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    """A tiny world and, beside it, a label store over its train keyframes (copied by every case)."""
    root = tmp_path_factory.mktemp("pristine")
    world = write_tiny_world(root / "world")
    tokens = [s.token for s in WorldStore.open(world).samples("train")]
    write_tiny_labels(root / "store", tokens, [0.5, 0.6, 0.7, 0.8][: len(tokens)])
    return root


def _edit_json(path: Path, edit: Callable[[dict], None]) -> None:
    d = json.loads(path.read_text())
    edit(d)
    path.write_text(json.dumps(d))


def _trip_edit(edit: Callable[[dict], None]) -> Callable[[Path], Callable]:
    def setup(root: Path) -> Callable:
        _edit_json(root / "world" / TRIP, edit)
        return lambda: WorldStore.open(root / "world").trips()

    return setup


def _set(*keys, value):
    def edit(d):
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value

    return edit


def _delete(*keys):
    def edit(d):
        for k in keys[:-1]:
            d = d[k]
        del d[keys[-1]]

    return edit


def _world_json(edit) -> Callable[[Path], Callable]:
    def setup(root: Path) -> Callable:
        _edit_json(root / "world" / "world.json", edit)
        return lambda: WorldStore.open(root / "world").trips()

    return setup


def _write(rel: str, data: bytes, then: Callable[[Path], Callable]) -> Callable[[Path], Callable]:
    def setup(root: Path) -> Callable:
        (root / rel).write_bytes(data)
        return then(root)

    return setup


def _truncate(rel: str, then: Callable[[Path], Callable]) -> Callable[[Path], Callable]:
    def setup(root: Path) -> Callable:
        data = (root / rel).read_bytes()
        (root / rel).write_bytes(data[: len(data) // 2])
        return then(root)

    return setup


def _store(root: Path) -> Callable:
    def run():
        store = LabelStore.open(root / "store")
        return [store.read(t) for t in store.tokens]

    return run


def _index(edit) -> Callable[[Path], Callable]:
    def setup(root: Path) -> Callable:
        _edit_json(root / "store" / "index.json", edit)
        return _store(root)

    return setup


def _npz(rel: str, **arrays) -> Callable[[Path], Callable]:
    def setup(root: Path) -> Callable:
        (root / rel).write_bytes(_npz_bytes(**arrays))
        return _store(root)

    return setup


def _sample_gt(root: Path) -> Callable:
    return lambda: WorldStore.open(root / "world").samples()


def _map(root: Path) -> Callable:
    return lambda: WorldStore.open(root / "world").locations()


def _lidar(root: Path) -> Callable:
    def run():
        store = WorldStore.open(root / "world")
        return store.ground_lidar(store.trips()[0].frames[0])

    return run


def _evaluate(pred: object = None, gt: object = None, masks: object = None, raw: dict | None = None,
              mask_provenance: Provenance | None = None):
    """scripts/evaluate.py on files written from these objects (raw: file name -> bytes written as is)."""

    def setup(root: Path) -> Callable:
        from mapping.eval.io import save_masks

        files = {"pred.json": pred if pred is not None else {KF: []}, "gt.json": gt if gt is not None else {KF: []}}
        for name, obj in files.items():
            (root / name).write_text(obj if isinstance(obj, str) else json.dumps(obj))
        if masks is not None:
            save_masks(root / "m.npz", masks, provenance=mask_provenance)
        for name, data in (raw or {}).items():
            (root / name).write_bytes(data)

        def run():
            from scripts.evaluate import main

            argv = ["--pred", str(root / "pred.json"), "--gt", str(root / "gt.json"), "--out", str(root / "out")]
            if masks is not None or "m.npz" in (raw or {}):
                argv += ["--masks", str(root / "m.npz")]
            if main(argv) != 0:
                raise ValueError("exit 2")

        return run

    return setup


def _npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def _dup(token: str, body: str) -> str:
    return "{" + f'"{token}": {body}, "{token}": {body}' + "}"


def _checkpoint(kind: str, entry: str = "init_from") -> Callable[[Path], Callable]:
    def setup(root: Path) -> Callable:
        from mapping.train.semisup import checkpoint_steps, load_pretrained_weights

        path = crafted(root / "ckpt.pt", root / "pwned") if kind == "crafted" else bad_file(root / "ckpt.pt", kind)
        if entry == "extend_by_steps_of":
            return lambda: checkpoint_steps(path)
        return lambda: load_pretrained_weights(torch.nn.Linear(2, 2), path)

    return setup


def _bev(setup_file: Callable[[Path], dict]) -> Callable[[Path], Callable]:
    def setup(root: Path) -> Callable:
        from mapping.labels.records import FieldRecord, GroupResult, RenderRecord

        keyframes = {t: {"trip": "trip0", "coverage": 0.5, **k} for t, k in setup_file(root)["keyframes"].items()}
        grid = {"x_range": [0.0, 2.0], "y_range": [0.0, 2.0], "resolution": 0.5, "pad_px": 0}
        render = RenderRecord.from_json({"version": 2, "name": "bev", "keyframes": keyframes,
                                         "settings": {"grid": grid, "alpha_threshold": 0.5, "camera_height": 10.0}})
        field = FieldRecord.from_json({"version": 2, "group": "group", "location": "loc0", "trips": ["trip0"],
                                       "poses": "recorded", "origin": [0.0, 0.0, 0.0], "field": "field.pt",
                                       "stats": {"steps": 1, "seconds": 1.0, "it_per_s": 1.0, "losses": {}}})
        return lambda: GroupResult(root / "group", field, render).bev(KF)

    return setup


def _bev_truncated(root: Path) -> dict:
    (root / "group" / "bev").mkdir(parents=True)
    buf = io.BytesIO()
    np.savez_compressed(buf, classes=np.zeros((4, 4), np.uint8), observed=np.ones((4, 4), bool),
                        rgb=np.zeros((4, 4, 3), np.uint8), height=np.zeros((4, 4), np.float32))  # fmt: skip
    (root / "group" / "bev" / f"{KF}.npz").write_bytes(buf.getvalue()[:60])
    return {"keyframes": {KF: {"file": f"bev/{KF}.npz"}}}


def _missing_labels(root: Path) -> Callable:
    from mapping.train.dataset import MapDataset, TargetSpec, keyframes

    store = WorldStore.open(root / "world")
    frames = keyframes(store, "train")
    write_tiny_labels(root / "partial", [frames[0].sample.token], [0.5])
    labels = LabelStore.open(root / "partial")
    spec = TargetSpec(feature_stride=8, size_divisor=32, bev_grid=pseudo_label_grid(), depth_bins=None)
    data = DataConfig(targets="pseudo", label_store="x")
    return lambda: MapDataset(store.root, frames, data, spec, label_store=labels)


def _maptr(cfg: dict) -> Callable[[Path], Callable]:
    def setup(root: Path) -> Callable:
        from omegaconf import OmegaConf

        from scripts.export_maptr import check_groups

        return lambda: check_groups(OmegaConf.create(cfg))

    return setup


def _config(cls, **kw) -> Callable[[Path], Callable]:
    return lambda root: (lambda: cls(**kw))


# (case id, setup(root) -> action, error type, regex the message must match: the file or the field at fault)
CASES = [
    # ------------------------------------------------------------------ world store
    ("world_json_missing", lambda r: (shutil.rmtree(r / "world"), lambda: WorldStore.open(r / "world"))[1],
     DataError, r"world/world.json: file not found"),
    ("world_json_garbage", _write("world/world.json", b"{not json", lambda r: lambda: WorldStore.open(r / "world")),
     DataError, r"world.json: not valid JSON"),
    ("world_json_version", _world_json(_set("version", value=99)), DataError,
     r"world.json: unsupported format version 99"),
    ("world_config_edited", _world_json(lambda d: d.update(hash="abc", config={"a": 1}, sim_version=2)),
     DataError, r"world.json: field 'config' hashes to \w+, field 'hash' says abc"),
    ("location_name_dotdot", _world_json(lambda d: d["locations"][0].update(name="..")), DataError,
     r"world.json: locations\[0\].name: '..' cannot be a file name"),
    ("location_trips_not_list", _world_json(lambda d: d["locations"][0].update(trips="trip0")), DataError,
     r"world.json: locations\[0\].trips: expected a list"),
    ("camera_width_text", _trip_edit(lambda d: d["cameras"][0].update(width="wide")), DataError,
     r"trip.json: cameras\[CAM_FRONT\].width: expected a whole number, got 'wide'"),
    ("camera_height_null", _trip_edit(lambda d: d["cameras"][1].update(height=None)), DataError,
     r"trip.json: cameras\[CAM_BACK\].height: expected a whole number, got None"),
    ("camera_width_fraction", _trip_edit(lambda d: d["cameras"][0].update(width=64.5)), DataError,
     r"trip.json: cameras\[CAM_FRONT\].width: expected a whole number, got 64.5"),
    ("camera_width_negative", _trip_edit(lambda d: d["cameras"][0].update(width=-64)), DataError,
     r"trip.json: cameras\[CAM_FRONT\]"),
    ("camera_name_path", _trip_edit(lambda d: d["cameras"][0].update(name="CAM/../X")), DataError,
     r"trip.json: cameras.name: 'CAM/../X' cannot be a file name"),
    ("frame_timestamp_text", _trip_edit(lambda d: d["frames"][0].update(timestamp="noon")), DataError,
     rf"trip.json: frames\[{KF}\].timestamp: expected a finite number, got 'noon'"),
    ("frame_pose_missing", _trip_edit(_delete("frames", 0, "ego_to_world")), DataError,
     rf"trip.json: frames\[{KF}\]: missing field 'ego_to_world'"),
    ("frame_pose_shape", _trip_edit(lambda d: d["frames"][0].update(ego_to_world=[[1, 0], [0, 1]])), DataError,
     rf"frames\[{KF}\].ego_to_world: expected a finite \(4, 4\) array, got shape \(2, 2\)"),
    ("frame_token_path", _trip_edit(lambda d: d["frames"][0].update(token="../evil")), DataError,
     r"trip.json: frames.token: '../evil' cannot be a file name"),
    ("image_path_escapes", _trip_edit(lambda d: d["frames"][0]["images"].update(CAM_FRONT="../../../etc/passwd")),
     DataError, rf"frames\[{KF}\].images\[CAM_FRONT\]: file reference '../../../etc/passwd' leaves its folder"),
    ("image_path_absolute", _trip_edit(lambda d: d["frames"][0]["labels"].update(CAM_BACK="/etc/passwd")),
     DataError, rf"frames\[{KF}\].labels\[CAM_BACK\]: file reference '/etc/passwd' leaves its folder"),
    ("lidar_path_escapes", _trip_edit(lambda d: d["frames"][0].update(lidar="../../x.npy")), DataError,
     rf"frames\[{KF}\].lidar: file reference '../../x.npy' leaves its folder"),
    ("images_not_object", _trip_edit(lambda d: d["frames"][0].update(images=["a.png"])), DataError,
     rf"frames\[{KF}\].images: expected an object of camera name -> file"),
    ("trip_no_frames", _trip_edit(_set("frames", value=[])), DataError, r"trip.json: trip has no frames"),
    ("trip_version", _trip_edit(_set("version", value=7)), DataError, r"trip.json: unsupported format version 7"),
    ("gt_class_text", lambda r: (_edit_json(r / "world" / GT, lambda d: d[KF][0].update(cls="divider")),
                                 _sample_gt(r))[1], DataError, rf"gt.json: {KF}\[0\].cls: expected a whole number"),
    ("gt_points_text", lambda r: (_edit_json(r / "world" / GT, lambda d: d[KF][0].update(points="abc")),
                                  _sample_gt(r))[1], DataError, rf"gt.json: {KF}\[0\].points: not a numeric"),
    ("gt_keyframe_missing", lambda r: (_edit_json(r / "world" / GT, _delete(KF)), _sample_gt(r))[1], DataError,
     rf"gt.json: no GT for keyframe {KF}"),
    ("map_elements_missing", lambda r: ((r / "world/loc0/map.json").write_text("{}"), _map(r))[1], DataError,
     r"loc0/map.json: missing field 'elements'"),
    ("lidar_truncated", _truncate(f"world/loc0/trip0/LIDAR/{KF}.npy", _lidar), DataError,
     rf"LIDAR/{KF}.npy: not a readable .npy array"),
    ("image_truncated", _truncate(f"world/loc0/trip0/CAM_FRONT/{KF}.png",
                                  lambda r: lambda: read_image(r / f"world/loc0/trip0/CAM_FRONT/{KF}.png")),
     DataError, rf"CAM_FRONT/{KF}.png: not a readable image"),
    # ------------------------------------------------------------------ label store
    ("label_npz_truncated", _truncate(f"store/{KF}.npz", _store), DataError,
     rf"store/{KF}.npz: not a readable .npz, truncated or corrupt \(BadZipFile"),
    ("label_npz_garbage", _write(f"store/{KF}.npz", b"PK\x03\x04 garbage", _store), DataError,
     rf"store/{KF}.npz: not a readable .npz"),
    ("label_field_missing", _npz(f"store/{KF}.npz", classes=np.zeros(0, np.int64)), DataError,
     rf"store/{KF}.npz: missing field 'lengths'"),
    ("label_coverage_edited", lambda r: (_edit_json(r / "store/index.json",
                                                    lambda d: d["samples"][KF].update(coverage=0.25)), _store(r))[1],
     DataError, rf"{KF}.npz: field 'coverage' 0.5 differs from index.json's 0.25"),
    ("index_coverage_nan", _index(lambda d: d["samples"][KF].update(coverage=float("nan"))), DataError,
     rf"store/index.json: field 'samples.{KF}.coverage' must be a number in \[0, 1\], got nan"),
    ("index_coverage_above_one", _index(lambda d: d["samples"][KF].update(coverage=1.5)), DataError,
     rf"index.json: field 'samples.{KF}.coverage' must be a number in \[0, 1\], got 1.5"),
    ("index_coverage_text", _index(lambda d: d["samples"][KF].update(coverage="half")), DataError,
     rf"index.json: field 'samples.{KF}.coverage' must be a number in \[0, 1\], got 'half'"),
    ("index_token_path", _index(lambda d: d["samples"].update({"../evil": {"coverage": 0.5}})), DataError,
     r"index.json: field 'samples' has token '../evil', not file-name-safe"),
    ("index_grid_missing", _index(_delete("grid")), DataError, r"store/index.json: missing field 'grid'"),
    ("index_version", _index(_set("version", value=9)), DataError, r"index.json: field 'version' is 9"),
    ("index_provenance_garbled", _index(_set("provenance", value={"version": 1, "kind": "labels"})), DataError,
     r"index.json: field 'provenance' has no 'data'"),
    ("write_index_nan", lambda r: (lambda: write_index(r / "store", "h", {KF: float("nan")})), ValueError,
     r"store: coverage of 1 tokens is not in \[0, 1\]"),
    ("labels_missing_for_keyframes", _missing_labels, DataError,
     r"3 of 4 keyframes \(75.0%\) have no label in .*partial.*data.max_unlabelled=0"),
    # ------------------------------------------------------------------ evaluator inputs (scripts/evaluate.py)
    ("pred_token_twice", _evaluate(pred=_dup(KF, "[]")), ValueError, rf"pred.json: sample token '{KF}' appears more"),
    ("gt_token_twice", _evaluate(gt=_dup(KF, "[]")), ValueError, rf"gt.json: sample token '{KF}' appears more"),
    ("element_field_twice", _evaluate(pred='{"t": [{"cls": 0, "cls": 1, "points": [[0, 0], [1, 1]], "score": 1}]}'),
     ValueError, r"pred.json: an element names field 'cls' twice"),
    ("pred_not_json", _evaluate(pred="{oops"), ValueError, r"pred.json: not valid JSON"),
    ("pred_score_missing", _evaluate(pred={KF: [{"cls": 0, "points": [[0, 0], [1, 1]]}]}), ValueError,
     rf"pred.json: sample '{KF}' element 0: missing field 'score'"),
    ("masks_truncated", _evaluate(raw={"m.npz": b"PK\x03\x04\x14\x00"}), ValueError,
     r"m.npz: not a readable .npz archive \(BadZipFile"),
    ("masks_single_array", _evaluate(raw={"m.npz": _npy_bytes(np.ones(3))}), ValueError, r"m.npz: not an .npz archive"),
    ("masks_not_bool", _evaluate(raw={"m.npz": _npz_bytes(**{KF: np.ones((4, 2), np.float32)})}), ValueError,
     rf"m.npz: mask '{KF}' must be a 2-D bool array"),
    ("masks_other_data", _evaluate(raw={"gt.json.provenance.json": json.dumps(Provenance("world", "a", "aaa")
                                                                             .to_json()).encode()},
                                   masks={KF: np.ones((4, 2), bool)}, mask_provenance=Provenance("world", "b", "bbb")),
     ValueError, r"m.npz: made from b \(data hash bbb\), but .*gt.json from a \(data hash aaa\)"),
    # ------------------------------------------------------------------ checkpoints (init_from, extend_by_steps_of)
    ("init_from_empty", _checkpoint("empty"), CheckpointError, r"train.init_from: .*ckpt.pt: empty file"),
    ("init_from_truncated", _checkpoint("truncated"), CheckpointError, r"train.init_from: .*ckpt.pt: truncated"),
    ("init_from_garbage", _checkpoint("garbage"), CheckpointError,
     r"train.init_from: .*ckpt.pt: not a torch checkpoint"),
    ("init_from_crafted", _checkpoint("crafted"), CheckpointError, r"train.init_from: .*ckpt.pt: refused"),
    ("extend_by_crafted", _checkpoint("crafted", "extend_by_steps_of"), CheckpointError,
     r"train.extend_by_steps_of: .*ckpt.pt: refused"),
    ("extend_by_truncated", _checkpoint("truncated", "extend_by_steps_of"), CheckpointError,
     r"train.extend_by_steps_of: .*ckpt.pt: truncated"),
    # ------------------------------------------------------------------ reconstruction cache
    ("bev_render_truncated", _bev(_bev_truncated), DataError, rf"bev/{KF}.npz: not a readable BEV render \(BadZipFile"),
    ("bev_file_escapes", _bev(lambda r: {"keyframes": {KF: {"file": "../../x.npz"}}}), DataError,
     rf"keyframe '{KF}' file: file reference '../../x.npz' leaves its folder"),
    # ------------------------------------------------------------------ entry-script configs
    ("export_maptr_synthetic", _maptr({"source": {"kind": "synthetic"}, "maptr": {}}), ValueError,
     r"export_maptr.py exports a nuScenes dataset and needs source=nuscenes.*source=synthetic"),
    ("export_maptr_no_group", _maptr({"nuscenes": {}}), ValueError, r"needs the maptr group: add \+maptr=default"),
    ("train_resume_value", _config(TrainConfig, resume="maybe"), ValueError, r"train.resume must be true, false"),
    ("data_max_unlabelled", _config(DataConfig, max_unlabelled=2.0), ValueError, r"data.max_unlabelled must be in"),
]


def _tree(root: Path) -> dict[str, bytes | None]:
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


@pytest.mark.parametrize("setup, error, pattern", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_named_and_leaves_nothing(pristine, tmp_path, setup, error, pattern, capsys):
    root = tmp_path / "case"
    shutil.copytree(pristine, root)
    action = setup(root)
    before = _tree(root)
    with pytest.raises(error) as err:
        action()
    message = str(err.value)
    if message == "exit 2":  # an entry script: its message went to stderr
        message = capsys.readouterr().err
    assert re.search(pattern, message), f"{pattern!r} not in {message!r}"
    assert _tree(root) == before  # nothing written, nothing half written, no stub left
    assert not (root / "pwned").exists()


def test_there_are_enough_cases():
    assert len(CASES) >= 40 and len({c[0] for c in CASES}) == len(CASES)
