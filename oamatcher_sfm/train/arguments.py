"""Command-line arguments of training, shared by ``oamatcher-sfm train`` and the
``pipelines/train_*.py`` scripts. Every option left out keeps the value of the
chosen training preset (:mod:`oamatcher_sfm.train.config`), so the CLI cannot
drift from the dataclasses; the run's folder, weights, device and threads are the
fields of :class:`~oamatcher_sfm.train.run.TrainJob`.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..options import Command, at_least, device, fraction, positive, real
from .config import PRESETS, TrainConfig, preset


def _multiple_of_8(text: str) -> int:
    """A positive multiple of 8 (the network's coarse stride)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value <= 0 or value % 8:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive multiple of 8")
    return value


def add_stop_arguments(p: argparse.ArgumentParser, saved: str) -> None:
    """`--until HH:MM` and `--max-minutes M` of a training script; `saved` says
    what is written when it stops."""
    p.add_argument(
        "--until",
        default=None,  # not "": argparse would give it to _utc_time
        type=_utc_time,
        help=f"stop at HH:MM UTC ({saved})",
    )
    p.add_argument("--max-minutes", type=real(0), default=0.0)


def _size(text: str) -> tuple[int, int]:
    """``HxW``, both positive multiples of 8."""
    parts = text.lower().split("x")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"{text!r} is not HxW, e.g. 240x320")
    h, w = (_multiple_of_8(x) for x in parts)
    return h, w


def _utc_time(text: str) -> str:
    """``HH:MM``, a time of day."""
    try:
        hh, mm = (int(x) for x in text.split(":"))
    except ValueError:
        hh = mm = -1
    if not (0 <= hh < 24 and 0 <= mm < 60):
        raise argparse.ArgumentTypeError(f"{text!r} is not HH:MM, e.g. 07:30")
    return text


def _precision(text: str) -> str:
    from .optim import PRECISIONS  # torch: only once the flag is given

    if text not in (*PRECISIONS, "auto"):
        raise argparse.ArgumentTypeError(f"{text!r} is not one of {PRECISIONS} or auto")
    return text


def add_device_argument(p: argparse.ArgumentParser, default: str = "auto") -> None:
    """``--device`` of a training script: auto, cpu or cuda, refused at once
    where this machine has no CUDA device for ``cuda``."""
    p.add_argument(
        "--device",
        default=default,
        type=_train_device,
        metavar="{auto,cpu,cuda}",
        help="cuda: under torchrun, the GPU of each process's LOCAL_RANK "
        f"(default {default})",
    )


def _train_device(text: str) -> str:
    if text not in ("auto", "cpu", "cuda"):
        raise argparse.ArgumentTypeError(f"{text!r} is not auto, cpu or cuda")
    return device(text)  # a machine without CUDA: one sentence, not a traceback


def _model_preset(text: str) -> str:
    from ..model.config import PRESETS as MODEL_PRESETS

    if text not in MODEL_PRESETS:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not {' or '.join(MODEL_PRESETS)}"
        )
    return text


# option -> (config key, type, help); None default = the preset's value
_OPTIONS: dict[str, tuple[str, Callable[[str], Any], str]] = {
    "--model-preset": ("model_preset", _model_preset, "network preset: small or paper"),
    "--max-matches": (
        "max_matches_train",
        at_least(0),
        "cap of refined matches per batch",
    ),
    "--data": ("data__root", str, "photo folder (homography) or MegaDepth root"),
    "--kind": (
        "data__kind",
        str,
        "homography, synthetic, megadepth, colmap or several joined by +",
    ),
    "--scenes": ("data__scenes", str, "COLMAP scene folder(s) of a mixed kind"),
    "--rotation": ("data__rotation", real(0), "homography: max rotation, degrees"),
    "--perspective": ("data__perspective", real(0), "homography: corner jitter"),
    "--scene-info": ("data__scene_info", str, "MegaDepth scene-info npz file/folder"),
    "--max-side": (
        "data__max_side",
        _multiple_of_8,
        "MegaDepth: longer side after resizing",
    ),
    "--min-shared": (
        "data__min_shared",
        positive,
        "COLMAP: 3D points two images must share to form a pair",
    ),
    "--min-overlap": (
        "data__min_overlap",
        fraction,
        "COLMAP: shared points / the smaller image's observed points, 0 to 1",
    ),
    "--val-pairs": ("data__val_pairs", at_least(0), "held-out validation pairs"),
    "--workers": ("data__num_workers", at_least(0), "data-loader worker processes"),
    "--lr": ("optim__lr", real(0), "peak learning rate"),
    "--weight-decay": ("optim__weight_decay", real(0), "AdamW weight decay"),
    "--warmup-steps": ("optim__warmup_steps", at_least(0), "linear warm-up steps"),
    "--decay-every": ("optim__decay_every", positive, "steps between x0.5 drops"),
    "--grad-clip": ("optim__grad_clip", real(0, above=True), "max gradient norm"),
    "--batch-size": ("trainer__batch_size", positive, "pairs per process and step"),
    "--steps": ("trainer__max_steps", positive, "total optimiser steps"),
    "--precision": (
        "trainer__precision",
        _precision,
        "fp32, bf16-autocast, bf16-weights, auto",
    ),
    "--checkpoint-every": ("trainer__checkpoint_every_s", real(0), "seconds"),
    "--validate-every": ("trainer__validate_every", at_least(0), "steps (0: never)"),
    "--log-every": ("trainer__log_every", positive, "steps between log lines"),
    "--seed": ("trainer__seed", at_least(0), "seed of data and initialisation"),
    "--until": ("trainer__until", _utc_time, "stop at HH:MM UTC with a checkpoint"),
    "--max-minutes": ("trainer__max_minutes", real(0), "stop after this many minutes"),
}


MEMORY_FLAG = dict(
    choices=("retain", "release"),
    help="freed memory: release gives large blocks back to the kernel (glibc's "
    "default); retain keeps them for the next step (faster when every step has "
    "the same size; resident memory stays at its peak, and grows when sizes vary)",
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Declare the training options on ``p``."""
    from .run import TrainJob

    base, job = TrainConfig(), TrainJob()
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="homography",
        help="training preset (data kind, schedule, precision)",
    )
    p.add_argument("--out", type=Path, default=job.out, help="run folder")
    p.add_argument(
        "--size", metavar="HxW", type=_size, help="homography pairs: input size"
    )
    p.add_argument(
        "--zoom", type=real(1), help="homography: image-1 zoom within [1/zoom, zoom]"
    )
    p.add_argument("--init", type=Path, help="start from these model weights")
    add_device_argument(p, job.device)
    p.add_argument("--threads", type=positive, help="torch CPU threads of this process")
    p.add_argument("--memory", **MEMORY_FLAG, default=job.memory)
    for flag, (key, typ, text) in _OPTIONS.items():
        default = _get(base, key)
        p.add_argument(flag, type=typ, default=None, help=f"{text} (default {default})")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The preset of ``args.preset`` with every given option replaced."""
    cfg = preset(args.preset)
    overrides = {}
    for flag, (key, _, _) in _OPTIONS.items():
        value = getattr(args, flag.lstrip("-").replace("-", "_"))
        if value is not None:
            overrides[key] = value
    if args.size:
        h, w = args.size
        overrides.update(data__height=h, data__width=w)
    if args.zoom:
        overrides["data__scale"] = (1.0 / args.zoom, args.zoom)
    return cfg.replace(**overrides)


def _get(cfg: TrainConfig, key: str):
    obj = cfg
    for part in key.split("__"):
        obj = getattr(obj, part)
    return obj


class TrainCommand(Command):
    """``oamatcher-sfm train``: declared by ``add_arguments``, whose options keep
    the preset's values when left out (and ``--size`` / ``--zoom`` set two)."""

    def declare(self, p: argparse.ArgumentParser) -> None:
        add_arguments(p)

    def run(self, args: argparse.Namespace) -> int:
        fields = dataclasses.fields(self.job)
        job = self.job(**{f.name: getattr(args, f.name) for f in fields})
        return self.main(config_from_args(args), job)


def command() -> Command:
    """The ``train`` subcommand."""
    from .run import TrainJob, main

    return TrainCommand(
        name="train",
        help="train OAMatcher (homography pairs from photos, or MegaDepth)",
        description="Train or resume (OUT/last.pt) OAMatcher; writes OUT/model.pt, "
        "OUT/losses.jsonl and OUT/val.jsonl. Under torchrun it runs DDP.",
        main=main,
        job=TrainJob,
        inputs={},
        config=TrainConfig,
    )
