"""What the device computes fast: the one place `precision="auto"` is decided.

Both the `Matcher` (inference) and the trainer pick bfloat16 only where the
hardware multiplies bf16 natively: CUDA GPUs that support it, and CPUs with AMX
tiles or the AVX512-BF16 instructions, where oneDNN's bf16 matrix products and
convolutions run at about twice fp32's rate or more (EXPERIMENTS.md has the
figures). Elsewhere, an AVX2 CPU or an AVX-512 one without BF16, oneDNN
emulates bf16 (several times slower than fp32 where it was timed, on AVX2), so
``auto`` means fp32 there.
"""

from __future__ import annotations

import torch


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes in bfloat16 natively (see the module)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    for check in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        supported = getattr(torch.cpu, check, None)
        if supported is not None and supported():
            return True
    return False
