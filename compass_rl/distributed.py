"""Data-parallel training under ``torchrun``: process group, ranks and the DDP wrapper.

Under ``torchrun --nproc_per_node=K recipes/dagger_bc.py ...`` every process collects its
own DAgger data (its own seed, its own replay buffers), and the TBPTT loss runs through
:class:`torch.nn.parallel.DistributedDataParallel`, which averages gradients across the
processes, so every rank holds the same weights after every update. Rank 0 alone logs,
evaluates at the end and writes the checkpoint file; every rank writes its own buffers and
RNG state beside it. Without ``torchrun`` (no ``WORLD_SIZE``) all of this is a no-op.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from compass_rl.log import get_logger


@dataclass(frozen=True)
class DistInfo:
    """Where this process sits.

    Attributes:
        rank: this process's index (0 when not distributed).
        world_size: processes in the group (1 when not distributed).
    """

    rank: int = 0
    world_size: int = 1

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistInfo:
    """Join the process group ``torchrun`` describes through its environment variables,
    over ``nccl`` when CUDA is available, else ``gloo``.

    Returns:
        The rank and world size; ``DistInfo()`` when not started by ``torchrun``.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return DistInfo(rank=dist.get_rank(), world_size=dist.get_world_size())


def barrier(info: DistInfo) -> None:
    """Wait for every rank (no-op when not distributed)."""
    if info.distributed:
        dist.barrier()


#: Seed offset between ranks: each rank draws its own data from one run seed.
RANK_SEED_STRIDE = 1_000_003


def rank_seed(seed: int, rank: int) -> int:
    """The seed of rank ``rank``'s draws in a run seeded ``seed``."""
    return seed + RANK_SEED_STRIDE * rank


def wrap_ddp(module: torch.nn.Module, info: DistInfo) -> torch.nn.Module:
    """``module`` in DDP when distributed (unused parameters allowed: ψ learns only in the
    loop stage), else ``module`` itself."""
    if not info.distributed:
        return module
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(module, find_unused_parameters=True)


def shutdown(info: DistInfo) -> None:
    """Leave the process group."""
    if info.distributed and dist.is_initialized():
        dist.destroy_process_group()


def report_replicas(info: DistInfo, module: torch.nn.Module) -> None:
    """Each rank says the sum of its trainable weights (DDP keeps the replicas equal; a
    differing sum is a bug). No-op when not distributed."""
    if info.distributed:
        total = sum(float(p.double().sum()) for p in module.parameters() if p.requires_grad)
        get_logger(__name__).warning(f"rank {info.rank}/{info.world_size}: parameter sum "
                                     f"{total:.12e}")
