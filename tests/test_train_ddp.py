"""DDP on the CPU: two gloo processes started like torchrun (environment variables) train one epoch."""

from __future__ import annotations

import os
import socket

import torch
import torch.multiprocessing as mp
from hydra import compose, initialize_config_dir

from mapping.configs import register_configs, to_dataclass
from mapping.model.config import ModelConfig

from mapping.model.model import MapModel
from mapping.train import ddp
from mapping.train.config import TrainConfig
from mapping.train.run import build_trainer
from tests._train_fixtures import write_tiny_world
from tests.test_model import CONF
from tests.test_train_loop import NO_AUG, PLAIN

WORLD_SIZE = 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world_dir: str, out_dir: str, port: int, model_cfg) -> None:
    os.environ.update(
        RANK=str(rank), WORLD_SIZE=str(WORLD_SIZE), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port)
    )
    torch.set_num_threads(1)
    cfg = TrainConfig(batch_size=1, epochs=1, warmup_iters=0, lr=1e-3, log_dir=os.path.join(out_dir, "run"))
    trainer = build_trainer(world_dir, NO_AUG, cfg, model_cfg, PLAIN, device="cpu", seed=0)
    assert trainer.ctx.rank == rank and trainer.ctx.world_size == WORLD_SIZE
    seen: list[str] = []
    step = trainer.train_step

    def recording_step(batch):
        seen.extend(batch.tokens)
        return step(batch)

    trainer.train_step = recording_step
    report = trainer.fit()
    # parameters only: BN running stats are per process (DDP broadcasts rank 0's at each forward)
    state = {k: v.detach().clone() for k, v in trainer.model.named_parameters()}
    torch.save({"tokens": seen, "state": state, "evals": len(report.evals)}, os.path.join(out_dir, f"rank{rank}.pt"))
    ddp.shutdown(trainer.ctx)


def test_two_gloo_processes_shard_data_and_stay_in_sync(tmp_path):
    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        model_cfg = to_dataclass(compose(None, overrides=["+model=tiny", "model.decoder.layers=2"]).model, ModelConfig)
    world = write_tiny_world(tmp_path / "world")
    mp.spawn(_worker, args=(str(world), str(tmp_path), _free_port(), model_cfg), nprocs=WORLD_SIZE, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in range(WORLD_SIZE))
    # DistributedSampler: disjoint shards covering the 4 training samples, 2 steps per rank
    assert len(r0["tokens"]) == len(r1["tokens"]) == 2
    assert set(r0["tokens"]).isdisjoint(r1["tokens"]) and len(set(r0["tokens"]) | set(r1["tokens"])) == 4
    torch.manual_seed(0)
    initial = dict(MapModel(model_cfg).named_parameters())
    changed = 0
    for k, v in r0["state"].items():
        assert torch.equal(v, r1["state"][k]), k  # gradients all-reduced: identical parameters
        changed += not torch.equal(v, initial[k])
    assert changed > 0.5 * len(initial)  # and they did train
    assert r0["evals"] == 1 and r1["evals"] == 0  # rank 0 evaluates
    assert (tmp_path / "run" / "report.json").is_file()
