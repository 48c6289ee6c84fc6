"""Output folders written atomically: a temp folder beside the target, renamed at the end."""

from __future__ import annotations

import os
import secrets
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from slam.errors import LoopmapError
from slam.leftovers import exchange, removed_when_done


def check_output_dir(out: Path, force: bool) -> None:
    """Fail early (before any work) when ``out`` would overwrite something without --force."""
    if out.exists() and not out.is_dir():
        raise LoopmapError(f"output path {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise LoopmapError(f"output folder {out} is not empty: pass --force to replace it")


@contextmanager
def staged_output_dir(out: Path, force: bool = False) -> Iterator[Path]:
    """Yield a temp folder; on success it replaces ``out``, on any error it is removed and
    ``out`` is left exactly as it was.

    Killed at any moment (SIGKILL included), ``out`` is the previous output or the new one,
    whole, and the temp folder is removed by a watcher (``slam.leftovers``): the new output
    takes the place of the previous one in one atomic swap, which the temp folder's name then
    holds. Where the file system cannot swap, the previous output is moved aside first and
    the watcher puts it back if the process ends before the new one is in place."""
    out = Path(out).absolute()
    check_output_dir(out, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    token = f"{os.getpid()}-{secrets.token_hex(4)}"
    staging = out.with_name(f".{out.name}.tmp-{token}")
    previous = out.with_name(f".{out.name}.old-{token}")
    with removed_when_done([staging, previous], restore=[(previous, out)]):
        staging.mkdir()
        try:
            yield staging
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        if not (out.exists() and exchange(staging, out)):
            if out.exists():
                out.rename(previous)
            staging.rename(out)
