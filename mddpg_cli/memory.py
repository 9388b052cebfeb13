"""Keep freed memory for reuse (glibc only; elsewhere a no-op).

One update allocates a few dozen activation and gradient tensors of 0.1-1.5 MB and frees
them again. By default glibc serves blocks that size with fresh `mmap`ed pages, or
returns the top of the heap to the system after each free; either way every update
page-faults on several MB of new memory (about 400 faults per update of three
256-256 agents, a quarter of its time here). Fixing the mmap threshold at 64 MB and
never trimming the heap lets freed blocks be reused as they are. Memory that was once
in use stays with the process, which the peak resident figure already counts.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def keep_freed_memory() -> bool:
    """Tell glibc's malloc to reuse freed blocks; True if it took the settings."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl has no mallopt)
        return False
    ok = mallopt(_M_MMAP_THRESHOLD, 64 << 20) and mallopt(_M_TRIM_THRESHOLD, 1 << 30)
    return bool(ok)
