"""Giving memory the process has freed back to the system.

glibc's malloc keeps what a process frees for its next allocations: the pages of a freed
block inside its heap stay resident until the heap's top is free (``M_TRIM_THRESHOLD``), and
freeing a large block raises the size below which blocks come from the heap instead of
their own mapping (the dynamic ``M_MMAP_THRESHOLD``). A long build allocates and frees
clouds of every size scan after scan, among blocks it keeps (descriptors, records), so its
resident memory grew with the bag by what lay free between them (docs/benchmarks.md,
hour-long bags). ``malloc_trim`` returns the free pages anywhere in the heaps.
"""

from __future__ import annotations

import ctypes
import functools


@functools.cache
def _malloc_trim():
    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):  # not glibc: its allocator keeps its own policy
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


def release_free_memory() -> None:
    """Return the pages malloc holds free to the system (glibc; elsewhere nothing)."""
    trim = _malloc_trim()
    if trim is not None:
        trim(0)
