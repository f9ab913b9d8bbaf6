"""The trainer on a tiny store-format world: schedule, optimiser groups, overfitting, resume, report."""

from __future__ import annotations

import io
import json
import math
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir

from mapping.configs import register_configs, to_dataclass
from mapping.model.config import ModelConfig
from mapping.train.assign import AssignConfig, CostConfig
from mapping.train.config import AugmentConfig, DataConfig, LossConfig, TrainConfig
from mapping.train.dataset import collate
from mapping.train.run import build_trainer
from mapping.train.run_report import RunReport
from mapping.train.trainer import build_optimizer, lr_factor
from tests._train_fixtures import write_tiny_world
from tests.test_model import CONF

PLAIN = AssignConfig(mask_aware=False, cost=CostConfig(dice_weight=0.0))
NO_AUG = DataConfig(augment=AugmentConfig(enabled=False))


@pytest.fixture(scope="module")
def tiny_model() -> ModelConfig:
    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        # dropout off: the overfit check should see optimisation, not dropout noise
        cfg = compose(None, overrides=["+model=tiny", "model.decoder.dropout=0.0", "model.decoder.layers=2"])
    return to_dataclass(cfg.model, ModelConfig)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return write_tiny_world(tmp_path_factory.mktemp("world"))


def _trainer(world, model_cfg, **train):
    cfg = TrainConfig(**{"batch_size": 2, "warmup_iters": 2, "lr": 2e-3, **train})
    return build_trainer(world, NO_AUG, cfg, model_cfg, PLAIN, device="cpu", seed=1)


def test_lr_schedule_values():
    cfg = TrainConfig(warmup_iters=10, warmup_ratio=0.25, min_lr_ratio=0.01)
    assert lr_factor(0, 100, cfg) == pytest.approx(0.25)  # cosine(0) = 1, warm-up starts at the ratio
    assert lr_factor(5, 100, cfg) == pytest.approx((0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * 0.05))) * 0.625)
    assert lr_factor(50, 100, cfg) == pytest.approx(0.01 + 0.99 * 0.5)
    assert lr_factor(100, 100, cfg) == pytest.approx(0.01) and lr_factor(150, 100, cfg) == pytest.approx(0.01)


def test_optimizer_groups(tiny_model):
    from mapping.model.model import MapModel

    model = MapModel(tiny_model)
    opt = build_optimizer(model, TrainConfig(lr=1e-3, backbone_lr_mult=0.1, weight_decay=0.02))
    heads, backbone = opt.param_groups
    assert backbone["name"] == "backbone" and backbone["lr"] == pytest.approx(1e-4) and heads["lr"] == pytest.approx(1e-3)
    ids = [id(p) for g in opt.param_groups for p in g["params"]]
    assert len(ids) == len(set(ids)) == len(list(model.parameters()))
    assert {id(p) for p in backbone["params"]} == {id(p) for p in model.backbone.parameters()}
    assert all(g["weight_decay"] == 0.02 for g in opt.param_groups)


def test_overfits_a_fixed_batch(world, tiny_model):
    trainer = _trainer(world, tiny_model, warmup_iters=0, grad_clip=10.0)
    batch = collate([trainer.train_set[0], trainer.train_set[1]])
    first = trainer.train_step(batch).terms
    for _ in range(25):
        last = trainer.train_step(batch).terms
    assert float(last["loss"]) < 0.6 * float(first["loss"]), (first["loss"], last["loss"])
    for name in ("cls", "pts", "bev_seg", "depth"):
        assert float(last[name]) < float(first[name]), name
    assert trainer.state.step == 26


def _params(trainer) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in trainer.model.state_dict().items()}


def test_resume_reproduces_the_uninterrupted_run(world, tiny_model, tmp_path):
    straight = _trainer(world, tiny_model, epochs=2, log_dir=str(tmp_path / "a"), resume=False)
    report = straight.fit()
    assert report.steps == 4 and report.epochs == 2  # 4 samples, batch 2
    # stop after 1 step (mid-epoch) and after 3 (mid second epoch), resuming each time from last.pt
    for stop in (1, 3, 0):
        run = _trainer(world, tiny_model, epochs=2, log_dir=str(tmp_path / "b"), max_steps=stop)
        run.fit()
    assert run.state.step == 4 and run.state.epoch == 2
    a, b = _params(straight), _params(run)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    torch.testing.assert_close(run.optimizer.param_groups[0]["lr"], straight.optimizer.param_groups[0]["lr"])
    assert [h.step for h in run.state.history] == [2, 4]


def test_extend_by_steps_of_adds_the_checkpoints_steps_as_whole_epochs(world, tiny_model, tmp_path):
    pre = _trainer(world, tiny_model, epochs=2, log_dir=str(tmp_path / "pre"), max_steps=3)
    pre.fit()
    ckpt = tmp_path / "pre" / "checkpoints" / "last.pt"
    assert pre.state.step == 3 and ckpt.is_file()
    fresh = _trainer(world, tiny_model, epochs=1)
    run = _trainer(world, tiny_model, epochs=1, log_dir=str(tmp_path / "run"), extend_by_steps_of=str(ckpt))
    assert run.cfg.epochs == 1 + 2  # 3 steps at 2 steps an epoch: 2 more epochs
    a, b, p = _params(fresh), _params(run), _params(pre)
    assert all(torch.equal(a[k], b[k]) for k in a)  # the other run's weights are not loaded
    assert not all(torch.equal(p[k], b[k]) for k in p)
    report = run.fit()
    assert report.steps == 6 and report.epochs == 3
    with pytest.raises(FileNotFoundError, match="train.extend_by_steps_of: no checkpoint file"):
        _trainer(world, tiny_model, epochs=1, extend_by_steps_of=str(tmp_path / "missing.pt"))
    torch.save({"model": {}}, tmp_path / "bare.pt")
    with pytest.raises(ValueError, match="not a training checkpoint with a step count"):
        _trainer(world, tiny_model, epochs=1, extend_by_steps_of=str(tmp_path / "bare.pt"))


def test_fit_evaluates_logs_and_reports(world, tiny_model, tmp_path):
    loss = LossConfig(dir_mode="self", dir_weight=0.002)
    trainer = _trainer(world, tiny_model, epochs=2, eval_every=1, log_dir=str(tmp_path / "run"), loss=loss,
                       eval_figures=1)  # fmt: skip
    report = trainer.fit()
    assert [e.epoch for e in report.evals] == [1, 2]
    assert report.val_samples == 2 and report.train_samples == 4
    full = report.evals[-1].result("full")
    assert full.mode == "full" and full.num_samples == 2 and 0.0 <= full.mean_ap <= 1.0
    saved = json.loads((tmp_path / "run" / "report.json").read_text())
    assert saved["steps"] == 4 and "dir" in saved["losses"] and saved["evals"][0]["markdown"].startswith("| mode")
    assert saved["evals"][0]["results"][0]["mode"] == "full" and "boundary" in saved["evals"][0]["lengths"]["classes"]
    back = RunReport.from_json(saved)  # report.json is the record's JSON, read back to an equal record
    assert back.to_json() == json.loads(json.dumps(report.to_json()))
    lengths = back.evals[-1].lengths
    assert lengths.num_samples == 2 and lengths.of("boundary").gt_m > 0 and lengths.of("boundary").predicted_m >= 0
    assert "Validation AP" in (tmp_path / "run" / "report.md").read_text()
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir()) == ["epoch_1.pt", "epoch_2.pt", "last.pt"]
    assert any((tmp_path / "run" / "tb").iterdir())
    # a figure of predictions over GT at each evaluation, at the evaluation's step
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "run" / "tb"), size_guidance={"images": 0}).Reload()
    images = events.Images("val/predictions")
    assert [i.step for i in images] == [2, 4] and all(i.width > 100 and i.height > 100 for i in images)
    assert [s.step for s in events.Scalars("val/mAP/full")] == [2, 4]
    # the run ends with the table once and the paths of its files
    from mapping.train.summary import run_summary

    text = run_summary(report, tmp_path / "run", cwd=tmp_path)
    assert text.count("| mode |") == 1 and "report       run/report.md (report.json)" in text
    assert "checkpoints  run/checkpoints/last.pt" in text and "tensorboard --logdir run/tb" in text
    assert "python scripts/predict.py --checkpoint run/checkpoints/last.pt" in text
    assert f"{tmp_path}/run/report.md" in run_summary(report, tmp_path / "run", cwd=tmp_path / "elsewhere")


class _Terminal(io.StringIO):
    def isatty(self) -> bool:  # what tqdm asks before it draws (disable=None)
        return True


def test_progress_bars_on_a_terminal_only(world, tiny_model, monkeypatch):
    from mapping.train.progress import progress_bar

    # pytest's captured stderr is no terminal: no bar; nor where progress is off
    assert progress_bar(True, total=3).disable and progress_bar(False, total=3, file=_Terminal()).disable
    assert not progress_bar(True, total=3, file=_Terminal()).disable
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    _trainer(world, tiny_model, epochs=2, max_steps=3, eval_figures=0, name="bar").fit()
    text = terminal.getvalue()
    assert "train bar" in text and "3/3" in text and "loss=" in text and "<" in text  # "<" precedes the ETA
    assert "eval:" in text and "batch" in text


def test_graphed_model_equals_eager(device, world, tiny_model):
    # CUDA only (the CPU has no graphs): the replayed forward gives the eager outputs, a partial batch runs eagerly
    if not device.startswith("cuda"):
        pytest.skip("CUDA graphs need a CUDA device")
    from mapping.train.accelerate import GraphedModel

    trainer = _trainer(world, tiny_model, batch_size=2)
    trainer.model.to(device)
    batch = next(iter(trainer.loader)).to(device)
    graphed = GraphedModel(trainer.model, 2, amp=False)
    args = (batch.images, batch.intrinsics, batch.cam_to_ego, batch.img_aug)
    out, ref = graphed(*args), trainer.model(*args)
    assert graphed.failed is None, graphed.failed
    torch.testing.assert_close(out.points, ref.points, atol=1e-4, rtol=1e-4)
    one = graphed(*(a[:1] for a in args))  # another shape: eager
    assert one.points.shape[1] == 1
