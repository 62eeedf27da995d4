"""Process-group set-up for ``torchrun`` (DDP); a plain run is world size 1.

``torchrun --nproc_per_node=N pipelines/train_homography.py ...`` sets ``RANK``,
``LOCAL_RANK`` and ``WORLD_SIZE``; :func:`setup` reads them, picks NCCL with one
GPU per process when CUDA is available and gloo on CPUs, and returns the context.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import torch
import torch.distributed as dist

T = TypeVar("T")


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


class QuietExit(Exception):  # noqa: N818 (an exit, not an error)
    """Ends a rank that leaves the report to another (``status``: its exit code):
    rank 0, or the first rank whose set-up failed."""

    def __init__(self, status: int):
        super().__init__(status)
        self.status = status


def reporting() -> bool:
    """Whether this process reports to the user: rank 0, or a plain run."""
    return int(os.environ.get("RANK", "0")) == 0


def agreed(ctx: DistContext, step: Callable[[], T]) -> T:
    """``step()`` on every rank, then the ranks meet: when any failed, all stop
    together, the first rank that failed raising its error and the others
    :class:`QuietExit` (a rank left waiting for a failed one would hang until
    torchrun ended it, and say it was interrupted)."""
    if ctx.world == 1:
        return step()
    error: Exception | None = None
    try:
        value = step()
    except Exception as err:
        error = err
    failed = torch.zeros(ctx.world, device=ctx.device)
    failed[ctx.rank] = float(error is not None)
    dist.all_reduce(failed)
    if not failed.any():
        return value
    if error is not None and ctx.rank == int(failed.nonzero()[0]):
        raise error
    raise QuietExit(2)
