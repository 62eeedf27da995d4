"""Measure the full training step (GT, forward, losses, backward, AdamW).

    python -m oamatcher_sfm.train.benchmark --preset small --size 240x320 \
        --precision bf16-autocast --layout contiguous channels_last \
        --threads 1 --steps 8

Every (preset, size, precision, layout) gets its own trainer (fresh model, seed 0);
their steps are *interleaved* (step 1 of each, then step 2 of each, ...), all on
the same batches, so a load change on a shared machine hits every variant alike.
Prints one line per variant: the median CPU seconds of the process per step (with
one thread, the cost of a step on an idle core: the number to compare on a shared
machine), the minimum and median wall seconds after one warm-up step, steps per
CPU-hour and the loss after the last step; then the CPU seconds of preparing one
pair (photo, homography, augmentation, collate), which the trainer's data-loader
worker does beside the step.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import tempfile
import time
from argparse import Namespace

import torch

from ..memory import retain_freed_memory
from .arguments import MEMORY_FLAG

LAYOUTS = ("contiguous", "channels_last")


def _trainer(variant: tuple[str, str, str], max_matches: int, tmp: str, init: str):
    from ..model.config import preset as model_preset
    from ..model.oamatcher import OAMatcher
    from .config import TrainConfig
    from .trainer import TrainData, Trainer, load_init_weights

    preset, precision, layout = variant
    torch.manual_seed(0)
    conf = model_preset(preset).replace(matching__max_matches_train=max_matches)
    model = OAMatcher(conf)
    if init:
        load_init_weights(model, init)
    cfg = TrainConfig().replace(
        trainer__precision=precision,
        trainer__channels_last=layout == "channels_last",
        optim__warmup_steps=10,
        optim__lr=1e-3,
    )
    return Trainer(model, cfg, tmp, TrainData([]))


def _dataset(photos: str, size: tuple[int, int]):
    from .datasets.homography import HomographyConfig, HomographyPairs, list_photos

    cfg = HomographyConfig(height=size[0], width=size[1])
    return HomographyPairs(list_photos(photos), cfg)


def measure(
    variants: list[tuple[str, str, str]], size: tuple[int, int], args: Namespace
) -> tuple[list[dict], float]:
    """Per variant (preset, precision, layout): seconds per step, interleaved; and
    the median CPU seconds of preparing one batch. ``args``: the command's
    ``steps``, ``photos``, ``max_matches`` and ``init``."""
    from .sampling import collate

    steps = args.steps
    ds = _dataset(args.photos, size)
    with tempfile.TemporaryDirectory() as tmp:
        trainers = [_trainer(v, args.max_matches, tmp, args.init) for v in variants]
        wall = [[] for _ in variants]
        cpu = [[] for _ in variants]
        logs: list[dict] = [{} for _ in variants]
        data_cpu = []
        for s in range(steps + 1):
            c = time.process_time()
            batch = collate([ds[s]])
            data_cpu.append(time.process_time() - c)
            for k, trainer in enumerate(trainers):
                t, c = time.perf_counter(), time.process_time()
                logs[k] = trainer.train_step(batch)
                wall[k].append(time.perf_counter() - t)
                cpu[k].append(time.process_time() - c)
    out = []
    for k, (preset, precision, layout) in enumerate(variants):
        w, c = wall[k][1:], cpu[k][1:]
        out.append(
            {
                "preset": preset,
                "size": f"{size[0]}x{size[1]}",
                "precision": precision,
                "layout": layout,
                "min_s": min(w),
                "median_s": statistics.median(w),
                "cpu_s": statistics.median(c),
                "loss": logs[k]["loss"],
                "matches": logs[k]["matches"],
            }
        )
    return out, statistics.median(data_cpu[1:])


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", nargs="+", default=["small"])
    p.add_argument("--size", nargs="+", default=["240x320"], help="HxW")
    p.add_argument("--precision", nargs="+", default=["fp32", "bf16-autocast"])
    p.add_argument("--layout", nargs="+", default=list(LAYOUTS), choices=LAYOUTS)
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--max-matches", type=int, default=512)
    p.add_argument("--photos", default="../shared/data/train_photos")
    p.add_argument(
        "--init",
        default="",
        help="start every variant from these weights (e.g. the shipped ones, whose "
        "matches cost what a real run's do); default: fresh weights, seed 0",
    )
    p.add_argument("--memory", **MEMORY_FLAG, default="release")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.memory == "retain":
        retain_freed_memory()
    variants = list(itertools.product(args.preset, args.precision, args.layout))
    for size in args.size:
        h, w = (int(x) for x in size.split("x"))
        rows, data_s = measure(variants, (h, w), args)
        for r in rows:
            print(
                f"{r['preset']:6s} {r['size']:8s} {r['precision']:14s} "
                f"{r['layout']:13s} cpu {r['cpu_s']:.2f} s  wall min "
                f"{r['min_s']:.2f} median {r['median_s']:.2f} s  "
                f"{3600 / r['cpu_s']:.0f} steps/CPU-h  "
                f"loss {r['loss']:.2f}  matches {r['matches']:.0f}",
                flush=True,
            )
        print(f"data   {size:8s} cpu {data_s:.3f} s per pair (in the worker)")


if __name__ == "__main__":
    main()
