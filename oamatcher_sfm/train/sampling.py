"""Deterministic, resumable batching: sample ``n`` of step ``s`` on rank ``r``.

Datasets here are indexed by a global sample number and derive everything from it
(photo, homography, augmentation, or MegaDepth pair and epoch), so a run resumed at
step s sees exactly the batches it would have seen without the interruption, on any
number of processes (each rank takes its own slice of every step).
"""

from __future__ import annotations

from collections.abc import Iterator

import torch


def sample_index(step: int, k: int, batch_size: int, rank: int, world: int) -> int:
    """Global sample number of the k-th item of ``step`` on ``rank``."""
    return (step * world + rank) * batch_size + k


class StepBatchSampler(torch.utils.data.Sampler):
    """Infinite batch sampler starting at ``start_step``: yields lists of indices."""

    def __init__(self, start_step: int, batch_size: int, rank: int = 0, world: int = 1):
        self.start_step = start_step
        self.batch_size = batch_size
        self.rank = rank
        self.world = world

    def __iter__(self) -> Iterator[list[int]]:
        step = self.start_step
        while True:
            yield [
                sample_index(step, k, self.batch_size, self.rank, self.world)
                for k in range(self.batch_size)
            ]
            step += 1


def collate(items: list[dict]) -> dict:
    """Stack tensors of equal shape along a new batch dim; ints become a tensor;
    strings become a list."""
    out = {}
    for key in items[0]:
        vals = [it[key] for it in items]
        if torch.is_tensor(vals[0]):
            out[key] = torch.stack(vals)
        elif isinstance(vals[0], int | float):
            out[key] = torch.tensor(vals)
        else:
            out[key] = vals
    return out


def to_device(batch: dict, device: torch.device) -> dict:
    """A new dict with every tensor moved to ``device``."""
    return {
        k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v
        for k, v in batch.items()
    }
