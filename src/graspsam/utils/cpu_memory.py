"""Keep freed tensor memory in the process for reuse (CPU training on Linux with glibc).

torch's CPU allocator asks ``malloc`` for every tensor. glibc serves a request above its mmap
threshold (at most 32 MiB) with fresh pages from ``mmap`` and unmaps them on ``free``, so each large
activation or gradient of a training step is page-faulted in again at every step: at 1024 px a
MobileSAM + Rein step at batch 2 allocates dozens of such tensors (a 64 MiB ``clone`` took 21 ms on
the development machine against 3.7 ms into reused memory). With mmap off and the heap never
trimmed, freed blocks are reused instead. The process keeps its peak heap: resident memory does not
shrink after the peak, and measured peaks grew by 3-11 % (``docs/training.md``, "CPU memory reuse").

This changes the whole process's allocator, so it is called only where a process is given to
training: the engine's ``train()`` on a CPU run (``trainer.reuse_cpu_memory``, which
``graspsam train`` uses) and ``benchmarks/train_throughput.py``; never on import, never for inference.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["reuse_freed_memory"]

# mallopt parameter numbers from glibc's <malloc.h>.
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_NEVER_TRIM = 2**31 - 1  # mallopt takes an int: trim only above 2 GiB of free heap top

_applied = False


def reuse_freed_memory() -> bool:
    """Switch glibc's malloc to reuse freed memory (mmap off, no trimming); True once applied.

    Returns False, changing nothing, where the C library is not glibc (macOS, Windows, musl) or
    refuses a setting; the caller reports that, the allocator's defaults then stay in force.
    """
    global _applied
    if _applied:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # noqa: B018 - only glibc has it (musl's mallopt is a no-op stub)
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    # mallopt returns 1 on success, 0 on an unsupported parameter or value.
    if mallopt(_M_MMAP_MAX, 0) != 1 or mallopt(_M_TRIM_THRESHOLD, _NEVER_TRIM) != 1:
        return False
    _applied = True
    return True
