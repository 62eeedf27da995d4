"""`precision="auto"`: bf16 exactly where the device computes it natively."""

import pytest
import torch

from oamatcher_sfm import Matcher, MatcherConfig
from oamatcher_sfm.hardware import native_bf16
from oamatcher_sfm.train.optim import resolve_precision

CPU = torch.device("cpu")


def _cpu(monkeypatch, amx: bool, avx512_bf16: bool) -> None:
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)


@pytest.mark.parametrize(
    ("amx", "avx512_bf16", "native"),
    [(True, False, True), (False, True, True), (True, True, True)]
    + [(False, False, False)],
)
def test_auto_is_bf16_on_cpus_with_amx_or_avx512_bf16(
    monkeypatch, amx, avx512_bf16, native
):
    _cpu(monkeypatch, amx, avx512_bf16)
    assert native_bf16(CPU) is native
    # the matcher and the trainer decide alike
    expected = "bf16" if native else "fp32"
    assert Matcher(weights="random", device="cpu").precision == expected
    assert resolve_precision("auto", CPU) == ("bf16-autocast" if native else "fp32")
    # an explicit choice is kept on every CPU
    fp32 = Matcher(weights="random", conf=MatcherConfig(precision="fp32"))
    assert fp32.precision == "fp32" and resolve_precision("fp32", CPU) == "fp32"


def test_a_cpu_with_avx512_but_without_bf16_stays_fp32(monkeypatch):
    """oneDNN emulates bf16 on plain AVX-512 (`torch.ops.mkldnn.
    _is_mkldnn_bf16_supported` is true there), which is slower than fp32."""
    _cpu(monkeypatch, amx=False, avx512_bf16=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_supported", lambda: True)
    assert not native_bf16(CPU)
    assert resolve_precision("auto", CPU) == "fp32"


def test_the_precision_is_part_of_the_matcher_identity():
    fp32 = Matcher(weights="random", conf=MatcherConfig(precision="fp32"))
    bf16 = Matcher(weights="random", conf=MatcherConfig(precision="bf16"))
    assert "precision=fp32" in fp32.signature()
    assert fp32.signature() != bf16.signature()
    assert next(bf16.model.parameters()).dtype == torch.bfloat16
