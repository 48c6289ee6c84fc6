"""loopmap core: I/O, odometry, keyframes, loops, pose graph, map, simulator."""

import os

# small_gicp (and faiss, open3d) run OpenMP regions between long stretches of single-threaded
# Python; libgomp's default spin-wait then burns the second core while numpy waits for it.
# Measured on the orchard bag: odometry 438 s -> 74 s with identical poses. Must be set before
# the first OpenMP runtime loads, hence here; a user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"


def preload_modules(names: list[str] | tuple[str, ...]) -> None:
    """Import ``names`` now, ahead of the work that uses them (in a process or thread that
    would otherwise wait); one that cannot be imported is skipped, to raise with its message
    where it is used."""
    import importlib

    for name in names:
        try:
            importlib.import_module(name)
        except ImportError:
            continue


def release_freed_memory() -> None:
    """Collect garbage and hand the heap's free pages back to the system (glibc's
    ``malloc_trim``): numpy arrays of a few hundred kB are freed into the heap, where they
    stay resident until then. A no-op where the C library is not glibc."""
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
