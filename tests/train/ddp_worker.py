"""Run by test_distributed.py under ``torchrun --nproc_per_node=2`` (gloo, CPU):
two DDP steps on tiny homography pairs; each rank saves its weights and the
samples it saw, so the test can check that the ranks agree and split the data."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from oamatcher_sfm.model.oamatcher import OAMatcher
from oamatcher_sfm.train.config import TrainConfig
from oamatcher_sfm.train.datasets.homography import (
    HomographyConfig,
    HomographyPairs,
    list_photos,
)
from oamatcher_sfm.train.distributed import cleanup, setup
from oamatcher_sfm.train.run import build_model_config
from oamatcher_sfm.train.trainer import TrainData, Trainer


class _Recording(HomographyPairs):
    seen: list[int] = []

    def __getitem__(self, n: int) -> dict:
        self.seen.append(int(n))
        return super().__getitem__(n)


def main(photos: str, out: str) -> None:
    torch.set_num_threads(1)
    ctx = setup("cpu")
    cfg = TrainConfig(max_matches_train=32).replace(
        trainer__validate_every=0,
        trainer__log_every=1,
        data__num_workers=0,  # the samples are recorded in this process
        optim__warmup_steps=2,
        optim__lr=1e-3,
    )
    ds = _Recording(
        list_photos(photos, only="val")[:8], HomographyConfig(height=64, width=96)
    )
    torch.manual_seed(0)  # same initial weights on every rank (DDP also broadcasts)
    tr = Trainer(OAMatcher(build_model_config(cfg)), cfg, out, TrainData(ds), ctx)
    tr.fit(max_steps=2)
    state = {k: v.clone() for k, v in tr.pm.master.state_dict().items()}
    torch.save(
        {"state": state, "seen": ds.seen, "world": ctx.world},
        Path(out) / f"rank{ctx.rank}.pt",
    )
    cleanup()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
