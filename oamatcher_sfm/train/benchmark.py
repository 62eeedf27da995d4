"""Measure the full training step (GT, forward, losses, backward, AdamW).

    python -m oamatcher_sfm.train.benchmark --preset small --size 240x320 \
        --precision fp32 bf16-weights --threads 1 --steps 5

Prints one line per (preset, size, precision): the median CPU seconds of the process
per step (with one thread, the cost of a step on an idle core: the number to compare
on a shared machine), the minimum and median wall seconds over ``--steps`` steps
after one warm-up step, and the loss after the last step.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import torch


def measure(
    preset: str,
    size: tuple[int, int],
    precision: str,
    steps: int,
    photos: str,
    max_matches: int,
) -> dict:
    """Seconds per training step of one configuration (fresh model, seed 0)."""
    from ..model.config import preset as model_preset
    from ..model.oamatcher import OAMatcher
    from .config import TrainConfig
    from .datasets.homography import HomographyConfig, HomographyPairs, list_photos
    from .sampling import collate
    from .trainer import Trainer

    torch.manual_seed(0)
    conf = model_preset(preset).replace(matching__max_matches_train=max_matches)
    cfg = TrainConfig().replace(
        trainer__precision=precision, optim__warmup_steps=10, optim__lr=1e-3
    )
    ds = HomographyPairs(
        list_photos(photos), HomographyConfig(height=size[0], width=size[1])
    )
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(OAMatcher(conf), cfg, tmp, ds)
        times, cpu, logs = [], [], {}
        for s in range(steps + 1):
            batch = collate([ds[s]])
            t, c = time.perf_counter(), time.process_time()
            logs = trainer.train_step(batch)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
    times, cpu = times[1:], cpu[1:]
    return {
        "preset": preset,
        "size": f"{size[0]}x{size[1]}",
        "precision": precision,
        "min_s": min(times),
        "median_s": statistics.median(times),
        "cpu_s": statistics.median(cpu),
        "loss": logs["loss"],
        "matches": logs["matches"],
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", nargs="+", default=["small"])
    p.add_argument("--size", nargs="+", default=["240x320"], help="HxW")
    p.add_argument("--precision", nargs="+", default=["fp32", "bf16-weights"])
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--max-matches", type=int, default=512)
    p.add_argument("--photos", default="../shared/data/train_photos")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    for preset in args.preset:
        for size in args.size:
            h, w = (int(x) for x in size.split("x"))
            for prec in args.precision:
                r = measure(
                    preset, (h, w), prec, args.steps, args.photos, args.max_matches
                )
                print(
                    f"{r['preset']:6s} {r['size']:8s} {r['precision']:14s} "
                    f"cpu {r['cpu_s']:.2f} s  wall min {r['min_s']:.2f} "
                    f"median {r['median_s']:.2f} s  "
                    f"loss {r['loss']:.2f}  matches {r['matches']:.0f}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
