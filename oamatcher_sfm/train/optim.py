"""AdamW, the warm-up + step-decay schedule, and the three precision modes.

Precision modes (``TrainerConfig.precision``):

- ``auto``: :func:`resolve_precision` picks one of the three for the device.
- ``fp32``: plain float32.
- ``bf16-autocast``: ``torch.autocast`` in bfloat16 around the forward pass (the
  usual mixed precision; fast on GPUs, slow on CPUs whose autocast backward casts a
  lot).
- ``bf16-weights``: the network itself runs in bfloat16 (weights, activations and
  gradients), while an fp32 *master* copy owns the optimiser: after backward the
  bf16 gradients are copied into the master's fp32 ``.grad``, AdamW steps there
  and the result is rounded back into the bf16 network. Small updates are thus
  accumulated in fp32 and not lost to bf16 rounding (8 mantissa bits). On CPUs with
  AMX / AVX512-BF16 it is faster than fp32, about as fast as autocast
  (EXPERIMENTS.md has the figures).
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from ..hardware import native_bf16
from .config import OptimConfig

PRECISIONS = ("fp32", "bf16-autocast", "bf16-weights")


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto``: bf16 autocast where the device computes bf16 natively
    (`hardware.native_bf16`: GPUs that support it, CPUs with AMX or AVX512-BF16),
    else fp32. Autocast learned as well as fp32 in the overfitting runs; bf16
    weights failed to learn in one of three, so they are opt-in
    (``bf16-weights``)."""
    if precision != "auto":
        return precision
    return "bf16-autocast" if native_bf16(device) else "fp32"


def channels_last(setting: bool | None, precision: str) -> bool:
    """Whether the network trains with channels-last convolutions: ``setting``, or
    where it is None, with bf16 (the layout of oneDNN's bf16 kernels) and not in
    fp32, where NHWC slowed a step by 1.2-1.4x on an AVX2 CPU (small preset, fp32,
    `python -m oamatcher_sfm.train.benchmark --layout contiguous channels_last`:
    6.5 against 8.9 s at 480x480 and 2 threads, 4.0 against 5.1 s at 240x320 and
    one)."""
    return precision != "fp32" if setting is None else setting


def lr_factor(step: int, cfg: OptimConfig) -> float:
    """Multiplier of ``cfg.lr`` at ``step``: linear warm-up from ``warmup_start``
    to 1 over ``warmup_steps``, then x``decay_factor`` every ``decay_every``."""
    if step < cfg.warmup_steps:
        return cfg.warmup_start + (1.0 - cfg.warmup_start) * step / cfg.warmup_steps
    drops = (step - cfg.warmup_steps) // max(cfg.decay_every, 1)
    return cfg.decay_factor**drops


def build_optimizer(
    model: nn.Module, cfg: OptimConfig
) -> tuple[torch.optim.AdamW, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW on every parameter (decoupled weight decay) and its LambdaLR."""
    opt = torch.optim.AdamW(
        model.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay
    )
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg))
    return opt, sched


class PrecisionModel:
    """The fp32 ``master`` module (saved, optimised) and the module that runs.

    For ``fp32`` / ``bf16-autocast`` both are the same object; for
    ``bf16-weights`` ``compute`` is a bf16 deep copy kept in sync with the master.
    """

    def __init__(self, master: nn.Module, precision: str):
        precision = resolve_precision(precision, next(master.parameters()).device)
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision '{precision}'; one of {PRECISIONS}")
        self.precision = precision
        self.master = master
        if precision == "bf16-weights":
            self.compute = copy.deepcopy(master).to(torch.bfloat16)
        else:
            self.compute = master

    def autocast(self, device: torch.device):
        """Context manager of the forward pass."""
        enabled = self.precision == "bf16-autocast"
        return torch.autocast(device.type, dtype=torch.bfloat16, enabled=enabled)

    def input_dtype(self) -> torch.dtype:
        return torch.bfloat16 if self.precision == "bf16-weights" else torch.float32

    def grads_to_master(self) -> None:
        """Move the compute module's gradients into the master (fp32)."""
        if self.compute is self.master:
            return
        for pm, pc in zip(
            self.master.parameters(), self.compute.parameters(), strict=True
        ):
            pm.grad = None if pc.grad is None else pc.grad.float()
            pc.grad = None

    @torch.no_grad()
    def master_to_compute(self) -> None:
        """Round the master weights into the compute module; copy buffers back
        (BatchNorm running statistics are updated by the compute module)."""
        if self.compute is self.master:
            return
        for pm, pc in zip(
            self.master.parameters(), self.compute.parameters(), strict=True
        ):
            pc.copy_(pm)
        for bm, bc in zip(self.master.buffers(), self.compute.buffers(), strict=True):
            bm.copy_(bc)

    @torch.no_grad()
    def buffers_to_compute(self) -> None:
        """After loading a master state: push its buffers into the compute copy."""
        if self.compute is self.master:
            return
        for pm, pc in zip(
            self.master.parameters(), self.compute.parameters(), strict=True
        ):
            pc.copy_(pm)
        for bm, bc in zip(self.master.buffers(), self.compute.buffers(), strict=True):
            bc.copy_(bm)
