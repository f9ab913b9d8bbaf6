"""Checkpoints are loaded weights-only: a crafted pickle runs nothing at any entry point, bad files are named.

Every entry point that reads a checkpoint gets a file whose unpickling would run a shell
command (`touch <marker>`): trainer resume (train.log_dir/checkpoints/last.pt),
train.init_from, train.extend_by_steps_of, scripts/predict.py's --checkpoint,
model.backbone.weights, the reconstruction's checkpoint.pt and field.pt, and MapTR info files
(restricted unpickler). Each must refuse it
naming the file, and the marker must not appear.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import pytest
import torch

from mapping.data.checkpoint import CheckpointError, load_checkpoint
from mapping.data.io import DataError
from mapping.train.assign import AssignConfig
from mapping.train.config import AugmentConfig, DataConfig, TrainConfig
from mapping.train.assign import CostConfig
from mapping.train.run import build_trainer
from tests._train_fixtures import write_tiny_world
from tests.test_train_loop import tiny_model  # noqa: F401 (a fixture)

PLAIN = AssignConfig(mask_aware=False, cost=CostConfig(dice_weight=0.0))
NO_AUG = DataConfig(augment=AugmentConfig(enabled=False))


class _Payload:
    """Unpickling this calls os.system: what a hostile checkpoint does."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def crafted(path: Path, marker: Path, kind: str = "zip") -> Path:
    """A checkpoint-looking file that runs `touch marker` when unpickled unsafely (torch zip or bare pickle)."""
    obj = {"model": {"w": torch.zeros(2)}, "state": {"step": 3}, "evil": _Payload(marker)}
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "zip":
        torch.save(obj, path)
    else:
        path.write_bytes(pickle.dumps(obj, protocol=2))
    return path


def bad_file(path: Path, kind: str) -> Path:
    """An empty, truncated or garbage .pt file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "garbage":
        path.write_bytes(b"this is not a checkpoint at all\n" * 4)
    else:
        torch.save({"model": {"w": torch.arange(1000.0)}}, path)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    return path


@pytest.mark.parametrize("kind", ["zip", "pickle"])
def test_loader_refuses_a_crafted_pickle_without_running_it(tmp_path, kind):
    marker = tmp_path / "pwned"
    path = crafted(tmp_path / "evil.pt", marker, kind)
    with pytest.raises(CheckpointError, match=r"init: .*evil\.pt"):
        load_checkpoint(path, "init")
    assert not marker.exists()
    # what the unsafe load would have done (the payload is real)
    torch.load(crafted(tmp_path / "evil2.pt", marker), weights_only=False)
    assert marker.exists()


@pytest.mark.parametrize("kind, message", [("empty", "empty file"), ("garbage", "not a torch checkpoint"),
                                           ("truncated", "truncated or corrupt")])
def test_loader_names_the_file_and_what_is_wrong(tmp_path, kind, message):
    path = bad_file(tmp_path / f"{kind}.pt", kind)
    with pytest.raises(CheckpointError, match=rf"resume: .*{kind}\.pt: {message}"):
        load_checkpoint(path, "resume")


def test_loader_reads_plain_checkpoints(tmp_path):
    obj = {"model": {"w": torch.ones(3)}, "state": {"step": 4, "history": [{"loss": 0.5}]}, "config": {"a": [1, "b"]}}
    torch.save(obj, tmp_path / "ok.pt")
    back = load_checkpoint(tmp_path / "ok.pt")
    assert torch.equal(back["model"]["w"], torch.ones(3))
    assert back["state"] == obj["state"] and back["config"] == obj["config"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return write_tiny_world(tmp_path_factory.mktemp("world"))


def _build(world, tiny_model, **train):
    cfg = TrainConfig(**{"batch_size": 2, "epochs": 1, "warmup_iters": 1, **train})
    return build_trainer(world, NO_AUG, cfg, tiny_model, PLAIN, device="cpu", seed=0)


@pytest.mark.parametrize("entry", ["resume", "init_from", "extend_by_steps_of"])
def test_training_entry_points_refuse_a_crafted_checkpoint(world, tiny_model, tmp_path, entry):
    marker = tmp_path / "pwned"
    run = tmp_path / "runs" / "r"
    if entry == "resume":
        evil = crafted(run / "checkpoints" / "last.pt", marker)
        kw = {"log_dir": str(run)}
    else:
        evil = crafted(tmp_path / "evil.pt", marker)
        kw = {"log_dir": str(run), entry: str(evil)}
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    with pytest.raises(CheckpointError, match="refused, it names a type or function outside the weights-only") as e:
        _build(world, tiny_model, **kw)
    assert str(evil) in str(e.value) and "posix.system" in str(e.value)
    assert not marker.exists()
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before  # no lock, no tb/, no run folder


@pytest.mark.parametrize("kind", ["empty", "garbage", "truncated"])
def test_resume_names_a_broken_checkpoint(world, tiny_model, tmp_path, kind):
    """(train.init_from / extend_by_steps_of with broken files: tests/test_bad_inputs.py)"""
    run = tmp_path / "runs" / "r"
    path = bad_file(run / "checkpoints" / "last.pt", kind)
    with pytest.raises(CheckpointError, match=rf"resume \(train.resume\): {path}: "):
        _build(world, tiny_model, log_dir=str(run))
    assert sorted(p.name for p in run.rglob("*")) == ["checkpoints", "last.pt"]  # no lock, no tb/ left


def test_backbone_weights_refuse_a_crafted_file(tmp_path):
    from mapping.model.backbone import ResNet, load_torchvision_state_dict
    from mapping.model.config import BackboneConfig

    marker = tmp_path / "pwned"
    evil = crafted(tmp_path / "resnet.pth", marker)
    with pytest.raises(CheckpointError, match=rf"model.backbone.weights: {evil}: refused"):
        load_torchvision_state_dict(ResNet(BackboneConfig()), evil)
    assert not marker.exists()


def test_reconstruction_checkpoint_and_field_refuse_a_crafted_file(tmp_path):
    from engine.recon.config import ReconConfig
    from engine.recon.optimize import load_checkpoint as load_recon_checkpoint
    from mapping.labels.reconstruct import _load_field

    marker = tmp_path / "pwned"
    evil = crafted(tmp_path / "checkpoint.pt", marker)
    with pytest.raises(ValueError, match=rf"reconstruction checkpoint: {evil}: refused"):
        load_recon_checkpoint(evil, recon=type("R", (), {"model": type("M", (), {"z": torch.zeros(1)})()})())
    poses = torch.eye(4, dtype=torch.float64)[None].numpy()
    with pytest.raises(DataError, match=rf"surfel field: {evil}: refused"):
        _load_field(evil, poses, ReconConfig(spacing=0.5, radius=2.0), torch.device("cpu"))
    assert not marker.exists()


def test_maptr_info_file_refuses_a_crafted_pickle(tmp_path):
    from mapping.labels.export_maptr import read_info_file

    marker = tmp_path / "pwned"
    path = tmp_path / "infos.pkl"
    path.write_bytes(pickle.dumps({"infos": [_Payload(marker)], "metadata": {}}, protocol=4))
    with pytest.raises(DataError, match=r"infos.pkl: not a readable info pickle \(refused global posix.system"):
        read_info_file(path)
    assert not marker.exists()


def test_predict_checkpoint_refuses_a_crafted_file(tmp_path):
    from mapping.train.inference import read_checkpoint

    marker = tmp_path / "pwned"
    evil = crafted(tmp_path / "last.pt", marker)
    with pytest.raises(CheckpointError, match=rf"--checkpoint: {evil}: refused"):
        read_checkpoint(evil)
    assert not marker.exists()
