"""Retaining freed memory: a large tensor allocated again after it was freed comes
from pages the process already has, not from fresh ones the kernel must map."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

# In a fresh interpreter (the setting is process-wide): the minor page faults of
# allocating, filling and freeing a 64 MiB tensor four times, after twelve
# more that let the heap grow to what the pattern needs (torch aligns such a
# tensor to 2 MiB, so glibc extends its heap a few times before a freed block fits).
PROBE = """
import json, resource, sys
import torch
from oamatcher_sfm.memory import retain_freed_memory
applied = retain_freed_memory() if sys.argv[1] == "retain" else None
for _ in range(12):
    torch.empty(16 * 2**20).fill_(1.0)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(4):
    torch.empty(16 * 2**20).fill_(1.0)
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(json.dumps({"applied": applied, "faults": faults}))
"""


def _probe(mode: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout)


def test_a_freed_large_tensor_is_reused_without_new_page_faults():
    retained = _probe("retain")
    if not retained["applied"]:
        pytest.skip("the C library is not glibc: retain_freed_memory changes nothing")
    default = _probe("default")
    pages = 4 * 64 * 2**20 // 4096  # what mapping the four tensors afresh touches
    assert default["faults"] > 0.9 * pages  # glibc maps each one again
    assert retained["faults"] < 0.05 * pages
