"""The recipe of the shipped default checkpoint, runnable and resumable.

Self-supervised homography pairs from ``../shared/data/train_photos`` (BSDS500:
train + test photos for training, the ``val`` photos held out for validation),
the ``small`` network at 240x320, batch 1, bf16 autocast on CPUs with native bf16
(else fp32; on a GPU the same recipe runs with bf16 autocast), AdamW (wd 0.1),
lr 5e-4 after a 100-step linear warm-up from 5e-5, x0.5 every 600 steps, gradient
clipping 0.5, the paper's losses and MLWS, at most 256 predicted + 256 GT matches
refined per step (the fine stage costs as much as the backbone). Why these
numbers: the step timings of ``python -m oamatcher_sfm.train.benchmark`` (in
EXPERIMENTS.md): one CPU core buys one step of the small network at 240x320 per
~1.4 s of CPU time (the paper network 3.6 s, fp32 2.4 s), so the small network
gets the most steps.

    nohup python pipelines/train_default.py --until 08:00 \
        > runs/default/train.log 2>&1 &

Rerunning the same command resumes from ``runs/default/last.pt``; ``--init`` starts
a new run folder from earlier weights (e.g. the shipped checkpoint);
``--model-preset paper`` trains the paper's network with the same recipe
(``pipelines/compare_presets.py`` runs both for the same CPU time).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import cv2
import torch

from oamatcher_sfm.errors import OAMatcherError
from oamatcher_sfm.options import at_least, positive
from oamatcher_sfm.train.arguments import (
    _model_preset,
    add_device_argument,
    add_stop_arguments,
)
from oamatcher_sfm.train.config import (
    DataConfig,
    OptimConfig,
    TrainConfig,
    TrainerConfig,
)
from oamatcher_sfm.train.distributed import QuietExit, reporting
from oamatcher_sfm.train.run import train

ROOT = Path(__file__).resolve().parents[1]


def recipe(
    until: str = "", max_minutes: float = 0.0, steps: int = 100000
) -> TrainConfig:
    """The default checkpoint's training configuration."""
    return TrainConfig(
        model_preset="small",
        max_matches_train=256,
        optim=OptimConfig(lr=5e-4, warmup_steps=100, warmup_start=0.1, decay_every=600),
        data=DataConfig(
            kind="homography",
            root=str(ROOT.parent / "shared" / "data" / "train_photos"),
            height=240,
            width=320,
            val_pairs=16,
            val_folder="val",
        ),
        trainer=TrainerConfig(
            batch_size=1,
            max_steps=steps,
            precision="auto",
            checkpoint_every_s=300.0,
            validate_every=250,
            log_every=10,
            seed=0,
            until=until,
            max_minutes=max_minutes,
        ),
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "default")
    add_stop_arguments(p, "checkpoint saved")
    p.add_argument("--steps", type=positive, default=100000)
    p.add_argument("--threads", type=positive, default=1, help="torch CPU threads")
    p.add_argument("--init", type=Path, help="start a new run from these weights")
    add_device_argument(p)
    p.add_argument(
        "--model-preset",
        default="small",
        type=_model_preset,
        help="network preset: small or paper",
    )
    p.add_argument(
        "--validate-every", type=at_least(0), default=250, help="steps (0: never)"
    )
    args = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO,
        format="[%(asctime)s %(name)s %(levelname)s] %(message)s",
        datefmt="%H:%M:%S",
    )
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)  # the pair generator's warps and blurs
    try:
        cfg = recipe(args.until or "", args.max_minutes, args.steps).replace(
            model_preset=args.model_preset,
            trainer__validate_every=args.validate_every,
        )
        path = train(
            cfg,
            args.out,
            args.init,
            args.device,
        )
    except QuietExit as stop:  # rank 0 (or the rank that failed) says why
        return stop.status
    except OAMatcherError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # saved after the step unless aborted at once
        print("interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    if reporting():
        print(f"model checkpoint: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
