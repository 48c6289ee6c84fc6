"""The one progress bar every command shows on stderr (rich), gone once the work is done."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


class Bar:
    """What a running bar (or a disabled one, which does nothing) is told."""

    def __init__(self, bar=None, task=None) -> None:
        self._bar, self._task = bar, task

    def advance(self) -> None:
        """One more item done."""
        if self._bar is not None:
            self._bar.advance(self._task)

    def update(self, done: int, total: int | None, **fields: float) -> None:
        """``done`` of ``total`` items, with new values for the bar's ``fields``."""
        if self._bar is not None:
            self._bar.update(self._task, completed=done, total=total, **fields)


@contextmanager
def progress_bar(title: str, total: int | None, enabled: bool = True, **fields: float) -> Iterator[Bar]:
    """A bar titled ``title`` over ``total`` items (unknown when None or 0), with a column per
    extra field (``loss=nan`` shows ``loss 0.1234``); a bar that shows nothing when not
    ``enabled``."""
    if not enabled:
        yield Bar()
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    shown = tuple(TextColumn(f"{name} {{task.fields[{name}]:.4f}}") for name in fields)
    columns = (TextColumn(title), BarColumn(), MofNCompleteColumn(), *shown, TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True), transient=True) as bar:
        yield Bar(bar, bar.add_task(title, total=total or None, **fields))
