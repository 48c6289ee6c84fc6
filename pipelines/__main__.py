"""The `map` program (`python -m pipelines`, or the `map` script).

Apart from the commands (`pipelines.cli`) because `map build`'s odometry process, spawned,
imports the program's main module again: from here that costs nothing, from the commands'
module 50 ms of typer before its first scan.
"""

from __future__ import annotations

import os
import sys


def main() -> None:
    """The `map` program: the command, then an exit without the interpreter's teardown.

    Every command has closed its files and renamed its outputs into place when it returns;
    what the teardown would still do is unload the libraries, which took 0.4-0.5 s after
    `map build` (open3d, gtsam, faiss, matplotlib; measured in docs/benchmarks.md). Errors
    that escape a command (bugs) leave the normal way, with their traceback."""
    try:
        from pipelines.cli import app

        app()
        code = 0
    except SystemExit as done:
        code = done.code
    if isinstance(code, str):  # sys.exit("message")
        print(code, file=sys.stderr)
        code = 1
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (`map dump-config | head -1`)
            pass
    os._exit(code or 0)


if __name__ == "__main__":
    main()
