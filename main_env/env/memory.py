"""Returning freed heap memory to the OS (glibc only; a no-op elsewhere).

MAIN's alignment allocates tens of megabytes of short-lived tensors per step. glibc raises
its mmap threshold after such frees, so later ones come from the heap, which fragments: a
soak run's RSS grew from 0.6 to 2.8 GB under a 128 MB cache limit. ``malloc_trim`` at each
episode start hands the free pages back (measured in docs/reliability.md).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_libc = None
if sys.platform.startswith("linux"):
    try:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        _libc.malloc_trim.argtypes = [ctypes.c_size_t]
    except (OSError, AttributeError):
        _libc = None


def trim() -> bool:
    """Release free heap pages; True if the C library did."""
    return bool(_libc is not None and _libc.malloc_trim(0))
