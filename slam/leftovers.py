"""Temporary files and folders that do not outlive their process, however it ends.

A process killed with SIGKILL runs no ``finally``: the temp folder it was filling would stay
beside the user's output for good. ``removed_when_done`` hands the temp paths to a small
watcher process that waits for this one to end (its end of a pipe closes, on exit or on any
kill) and then removes them. The watcher is in a session of its own, so a Ctrl-C or a
signal to the process group does not end it before it has cleaned up.
"""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence

# Run with ``python -S``: reads until EOF (its parent ended), then restores (a folder moved
# aside, where its place is empty) and removes.
_WATCHER = """
import json, os, shutil, sys
sys.stdin.buffer.read()
plan = json.loads(sys.argv[1])
for source, target in plan["restore"]:
    if os.path.lexists(source) and not os.path.lexists(target):
        os.rename(source, target)
for path in plan["remove"]:
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path, ignore_errors=True)
    elif os.path.lexists(path):
        os.unlink(path)
"""


@contextmanager
def removed_when_done(
    remove: Sequence[Path], restore: Sequence[tuple[Path, Path]] = ()
) -> Iterator[None]:
    """Inside the block, ``remove`` (temp paths the block creates) is removed once this
    process leaves the block or ends, SIGKILL included; ``restore`` pairs (source, target)
    first put ``source`` back at ``target`` where ``target`` is missing (an output moved
    aside to be replaced). The block keeps what it must by renaming it away from those paths.
    On leaving the block normally this waits for the removal."""
    plan = json.dumps({"remove": [str(p) for p in remove], "restore": [[str(a), str(b)] for a, b in restore]})
    watcher = subprocess.Popen(
        [sys.executable, "-S", "-c", _WATCHER, plan], stdin=subprocess.PIPE,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )
    try:
        yield
    finally:
        watcher.stdin.close()
        watcher.wait()


def watcher_pids(*needles: str) -> list[int]:
    """Pids of the running watchers of ``removed_when_done`` whose plan names a path that
    contains one of ``needles`` (read from /proc: for the kill tests and campaign, which must
    wait for a killed command's watcher before they look for leftovers)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                argv = (entry / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if b"-S" in argv and b"-c" in argv and any(n.encode() in a for a in argv for n in needles):
                pids.append(int(entry.name))
    return pids


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one atomic step (Linux renameat2 RENAME_EXCHANGE): at every
    moment each name holds one whole folder. False where the system or file system cannot;
    nothing has moved then."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    done = renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    return done == 0
