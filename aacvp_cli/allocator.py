"""The process's C allocator: keep freed memory for reuse instead of handing it back.

glibc's ``malloc`` serves every request above its mmap threshold (at most 32 MB) with a fresh
``mmap`` and unmaps it on ``free``. The network's cost volumes and their gradients are such
requests, made and dropped at every level of every view or training step, so each one is
page-faulted and zeroed by the kernel again: on the 2-core AMD EPYC of session 27 a 320 x 256
training step spent 61 % of its time in the kernel's ``clear_page`` (``perf``) and ran at 11-17
s, 6-7 s with the freed memory kept; one 640 x 480 / 1600 x 1200 view takes 10-34 % less
time, for 20-32 % more peak memory (``benchmarks/results_allocator.md``).

:func:`keep_freed_memory` turns glibc's mmap path off (``M_MMAP_MAX`` 0: every block comes from
the heap, whose free blocks are reused) and raises the trim threshold to its largest value, so
the heap is handed back only when more than 2 GB of it is free at its top. The process keeps its
high-water mark until it exits, and that mark is higher: a heap cannot hand back the gaps
between its blocks. Elsewhere (no glibc: macOS, Windows, musl) it does nothing.
``AACVP_MALLOC=system`` keeps glibc's own policy (for measuring the difference).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

#: glibc's mallopt parameters (malloc.h).
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
#: mallopt takes a C int: the largest trim threshold it accepts.
TRIM_THRESHOLD_MAX = 2**31 - 1
#: Environment variable: ``system`` leaves the allocator as it is.
ENV = "AACVP_MALLOC"

_applied: bool | None = None


def _glibc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version.restype = ctypes.c_char_p
        libc.gnu_get_libc_version()  # only glibc has it: AttributeError elsewhere (musl)
    except (OSError, AttributeError):
        return None
    return libc


def keep_freed_memory() -> bool:
    """Make glibc keep freed blocks for reuse (once per process); True when it is in effect.

    False where there is no glibc, where ``AACVP_MALLOC=system`` is set, or where glibc
    refuses a setting.
    """
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if os.environ.get(ENV, "").strip().lower() == "system":
        return False
    libc = _glibc()
    if libc is None:
        return False
    libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    libc.mallopt.restype = ctypes.c_int
    # mallopt returns 1 on success, 0 on error.
    _applied = bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(
        libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_MAX))
    return _applied
