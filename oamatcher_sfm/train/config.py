"""Training configuration: losses, optimiser/schedule, data and the trainer loop.

One frozen dataclass per concern, nested once in :class:`TrainConfig`. Presets are
functions that return fresh objects; the CLI reads its defaults from here.
Numbers without a comment come from the paper's Implementation Details and Training
Schemes (``../shared/papers/oamatcher.tex``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from ..model.config import config_from_dict, config_replace


@dataclass(frozen=True)
class LossConfig:
    """Weights and thresholds of the four losses and of MLWS."""

    alpha: tuple[float, float, float, float] = (1.0, 1.0, 0.2, 0.2)  # L_e L_a L_o L_c
    kappa: float = 0.01  # MLWS temperature, distances in units of the longer side
    eta: float = 8.0  # px: fine matches with |theta_gt| > eta are negatives
    depth_rel_thr: float = 0.2  # depth-consistency check of the depth warp (LoFTR)
    eps: float = 1e-6  # clamp of G and c before the logs


@dataclass(frozen=True)
class OptimConfig:
    """AdamW, linear warm-up, then step decay x ``decay_factor``."""

    lr: float = 8e-3  # paper's MegaDepth scheme at batch 32 (scale with batch)
    weight_decay: float = 0.1
    warmup_steps: int = 4800
    warmup_start: float = 0.1  # warm-up starts at lr * warmup_start (8e-4 / 8e-3)
    decay_every: int = 20000  # steps between two x0.5 drops
    decay_factor: float = 0.5
    grad_clip: float = 0.5  # max total gradient norm
    betas: tuple[float, float] = (0.9, 0.999)


@dataclass(frozen=True)
class DataConfig:
    """Where pairs come from and at which network input size."""

    kind: str = "homography"  # homography | synthetic | megadepth | colmap, or
    # several joined by "+" (alternating batches), e.g. homography+synthetic
    root: str = "../shared/data/train_photos"
    scenes: str = ""  # COLMAP scene folder(s) of a mixed kind (colmap alone: root)
    height: int = 240  # network input (multiple of 8); homography pairs only
    width: int = 320
    rotation: float = 30.0  # homography: max in-plane rotation, degrees
    scale: tuple[float, float] = (0.7, 1.4)  # homography: zoom of image 1
    perspective: float = 0.15  # homography: corner jitter, fraction of the crop
    max_side: int = 840  # MegaDepth, COLMAP: resize the longer side to this, pad
    min_shared: int = 50  # COLMAP: 3D points two images must share to form a pair
    min_overlap: float = 0.1  # COLMAP: shared points / the smaller observation count
    val_pairs: int = 32  # held-out pairs for validation
    val_folder: str = "val"  # photo sub-folder held out (homography)
    scene_info: str = ""  # MegaDepth: folder of scene-info npz files
    num_workers: int = 1  # data preparation off the training process's critical path


@dataclass(frozen=True)
class TrainerConfig:
    """Loop, precision, checkpoints, validation and logging."""

    batch_size: int = 1  # per process
    max_steps: int = 100000
    precision: str = "auto"  # auto | fp32 | bf16-autocast | bf16-weights (optim.py)
    channels_last: bool | None = None  # NHWC convolutions; None: with bf16 only, as
    # fp32 steps are slower in NHWC (measured in optim.channels_last)
    checkpoint_every_s: float = 300.0  # wall-clock seconds between checkpoints
    validate_every: int = 500  # steps; 0 disables
    log_every: int = 10  # steps between log-file lines
    seed: int = 0
    until: str = ""  # "HH:MM" UTC: stop (with a checkpoint) at this time; "" never
    max_minutes: float = 0.0  # stop after this many minutes; 0 never


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run needs besides the model's own config."""

    model_preset: str = "small"
    max_matches_train: int = 512  # cap of refined predicted (and of GT) matches; 0 =
    # the preset's. The fine stage dominates a CPU step, so the cap buys speed.
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    data: DataConfig = field(default_factory=DataConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`; an unknown key raises ``KeyError`` naming it."""
        return config_from_dict(cls, d)

    def replace(self, **overrides: Any) -> TrainConfig:
        """Copy with ``section__key=value`` (or top-level ``key=value``) replaced."""
        return config_replace(self, **overrides)


def homography() -> TrainConfig:
    """Self-supervised homography pairs from a photo folder (one CPU or GPUs)."""
    return TrainConfig()


def megadepth() -> TrainConfig:
    """The paper's MegaDepth scheme: 840 px, lr 8e-3 at batch 32, warm-up 3 epochs.

    The paper counts in epochs; with LoFTR's 38 300 pairs per epoch at batch 32 an
    epoch is about 1200 steps, so 3 epochs of warm-up are 3600 steps and the x0.5
    drop every 4 epochs is every 4800 steps.
    """
    return TrainConfig(
        model_preset="paper",
        optim=OptimConfig(lr=8e-3, warmup_steps=3600, decay_every=4800),
        data=DataConfig(kind="megadepth", root="", max_side=840),
        trainer=TrainerConfig(max_steps=36000),
    )


def colmap() -> TrainConfig:
    """Depth supervision from COLMAP reconstructions (``--data`` a scene with
    ``images/`` and a sparse model, or a folder of them). 480 px keeps a CPU step
    affordable; the final phase of a campaign raises ``max_side`` to 840."""
    return TrainConfig(
        optim=OptimConfig(lr=1e-3, warmup_steps=200, decay_every=4000),
        data=DataConfig(kind="colmap", root="", max_side=480),
    )


PRESETS = {"homography": homography, "megadepth": megadepth, "colmap": colmap}


def preset(name: str) -> TrainConfig:
    """A fresh training config for the preset ``name``."""
    if name not in PRESETS:
        raise ValueError(
            f"unknown train preset '{name}'; choose one of {sorted(PRESETS)}"
        )
    return PRESETS[name]()
