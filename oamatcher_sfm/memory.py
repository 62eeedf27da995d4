"""Keeping freed memory in the process, so that a training step does not pay the
kernel for fresh pages every time it allocates a large tensor.

glibc's malloc serves an allocation above its mmap threshold (32 MiB at most) with a
fresh ``mmap`` and returns it to the kernel when it is freed. A training step at
the Matcher's resolution allocates and frees tensors of hundreds of MiB (the
coarse score matrix of a 632x840 pair alone is 260 MiB), so every step maps them
again and the kernel zeroes every page on first touch (a page fault each).
:func:`retain_freed_memory` tells malloc to serve every allocation from its heap
and to keep what is freed there (the process's resident memory stays at its peak
instead of falling between steps). That pays when every step allocates the same
sizes; when sizes vary (pairs of several shapes), freed blocks often do not fit
the next request, the heap keeps growing and most of the gain is lost, which is
why training leaves it off unless asked (``--memory retain``). Where malloc is
not glibc's, it changes nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_MAX = -4
KEEP_ALL = 2**31 - 1  # trim the heap only when this much at its top is free


def retain_freed_memory() -> bool:
    """Ask glibc's malloc to serve allocations from its heap (no ``mmap``) and
    never to trim it; process-wide, for the rest of the run. False where the C
    library is not glibc (nothing is changed)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"))
    except (OSError, TypeError):  # no C library by that name (Windows)
        return False
    if not hasattr(libc, "gnu_get_libc_version"):  # musl, macOS: other parameters
        return False
    mallopt = libc.mallopt
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    return bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, KEEP_ALL))
