"""Process-group set-up for ``torchrun`` (DDP); a plain run is world size 1.

``torchrun --nproc_per_node=N pipelines/train_homography.py ...`` sets ``RANK``,
``LOCAL_RANK`` and ``WORLD_SIZE``; :func:`setup` reads them, picks NCCL with one
GPU per process when CUDA is available and gloo on CPUs, and returns the context.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistContext:
    """Where this process sits: ``rank`` of ``world`` and its ``device``."""

    rank: int
    world: int
    local_rank: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0


def single_process(device: torch.device | str = "cpu") -> DistContext:
    """The context of a plain run (rank 0 of 1) on ``device``."""
    return DistContext(0, 1, 0, torch.device(device))


def setup(device: str = "auto") -> DistContext:
    """Initialise the process group when launched by torchrun (idempotent).

    ``device``: "auto" (CUDA if available, else CPU), "cpu" or "cuda".
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device == "auto" else device == "cuda"
    dev = torch.device(f"cuda:{local}") if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    return DistContext(rank, world, local, dev)


def cleanup() -> None:
    """Tear down the process group if one was set up."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
