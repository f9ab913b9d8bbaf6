"""torch.distributed for training: process group from torchrun's environment, sharded loading, DDP.

One code path for one and many processes: the training loader always shards with a
DistributedSampler (one replica when not distributed), shuffled by (seed, epoch), so
the sample order of a run does not depend on how it is started. Rank 0 logs, evaluates
and writes checkpoints; the others wait at barriers.

Started by torchrun, RANK / WORLD_SIZE / LOCAL_RANK are set: NCCL on CUDA (one GPU per
local rank), gloo on the CPU. Tests start processes with torch.multiprocessing and
`init_process` (gloo, a file rendezvous).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler


@dataclass(frozen=True)
class DistContext:
    """This process's place in the job."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_from_env(device_type: str) -> DistContext:
    """Join the process group torchrun describes in the environment; a single process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device_type == "cuda":
        torch.cuda.set_device(local)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_type == "cuda" else "gloo")
    return DistContext(rank, world, local)


def init_process(rank: int, world_size: int, init_method: str, backend: str = "gloo") -> DistContext:
    """Join a process group explicitly (tests, torch.multiprocessing)."""
    dist.init_process_group(backend=backend, init_method=init_method, rank=rank, world_size=world_size)
    return DistContext(rank, world_size, rank)


def shutdown(ctx: DistContext) -> None:
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


def device_for(ctx: DistContext, requested: str) -> torch.device:
    """'auto' -> cuda:<local rank> when CUDA is present, else cpu; 'cuda' -> cuda:<local rank>."""
    if requested == "auto":
        requested = "cuda" if torch.cuda.is_available() else "cpu"
    if requested == "cuda":
        return torch.device("cuda", ctx.local_rank)
    return torch.device(requested)


def wrap(model: nn.Module, ctx: DistContext, device: torch.device, find_unused: bool = False) -> nn.Module:
    """DDP around the model when distributed; the model itself otherwise."""
    if not ctx.distributed:
        return model
    ids = [device.index] if device.type == "cuda" else None
    # grads as views of the all-reduce buckets: no extra copy (and no stride-mismatch copies)
    return DistributedDataParallel(
        model, device_ids=ids, find_unused_parameters=find_unused, gradient_as_bucket_view=True
    )


def unwrap(model: nn.Module) -> nn.Module:
    return model.module if isinstance(model, DistributedDataParallel) else model


def train_loader(
    dataset: Dataset,
    batch_size: int,
    ctx: DistContext,
    seed: int,
    collate_fn: Callable,
    num_workers: int = 0,
    pin_memory: bool = False,
) -> tuple[DataLoader, DistributedSampler]:
    """This rank's shard of the dataset, reshuffled per epoch by sampler.set_epoch."""
    sampler = DistributedSampler(dataset, num_replicas=ctx.world_size, rank=ctx.rank, shuffle=True, seed=seed)
    loader = DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        collate_fn=collate_fn,
        num_workers=num_workers,
        pin_memory=pin_memory,
        persistent_workers=False,  # workers must see the dataset's epoch (augmentation seed)
    )
    return loader, sampler


def reduce_mean(t: torch.Tensor) -> torch.Tensor:
    """Mean of a tensor over all processes (identity without a process group)."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return t
    t = t.clone()
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t / dist.get_world_size()


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()
