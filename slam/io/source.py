"""The reader interface every input kind implements: a streaming, sized iterable of scans."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator

from slam.errors import InputError
from slam.types import Scan, SourceInfo

# Warnings about individual scans stop being listed one by one after this many; a summary
# line says how many more there were (a bag with thousands of empty messages stays readable).
MAX_LISTED_SCAN_WARNINGS = 10


class ScanSource(ABC):
    """Scans of one input, streamed in stamp order with ``index`` 0, 1, 2, ...

    ``len()`` is the number of scans (messages or files) the input holds.  Iteration decodes
    one scan at a time; scans without any valid point are skipped with a line in
    ``info.warnings`` (so fewer than ``len()`` scans may come out, and indices stay
    consecutive over the scans that do), and iterating an input where no scan has a valid
    point raises :class:`InputError`.  Each iteration starts from the beginning again.
    """

    info: SourceInfo

    def __init__(self, info: SourceInfo) -> None:
        self.info = info
        self._skipped_scans = 0
        self._first_skipped: str | None = None  # the first skipped scan and why, for errors

    @abstractmethod
    def __len__(self) -> int:
        """Number of scans (messages or files) the input holds."""

    @abstractmethod
    def _raw_scans(self) -> Iterator[tuple[str, Scan]]:
        """Decoded scans with a label naming where each came from (for warnings).

        ``Scan.index`` is ignored; :meth:`__iter__` renumbers the scans it yields.
        """

    def warn(self, message: str) -> None:
        """Record a warning once (a repeated iteration does not duplicate it)."""
        if message not in self.info.warnings:
            self.info.warnings.append(message)

    def _warn_skipped(self, label: str, reason: str) -> None:
        self._skipped_scans += 1
        if self._first_skipped is None:
            self._first_skipped = f"{label}: {reason}"
        if self._skipped_scans <= MAX_LISTED_SCAN_WARNINGS:
            self.warn(f"skipped {label}: {reason}")

    def __iter__(self) -> Iterator[Scan]:
        self._skipped_scans = 0
        self._first_skipped = None
        yielded = 0
        stamps = _StampFilter()
        for label, scan in stamps.ordered(self._decoded_scans()):
            scan.index = yielded
            yielded += 1
            yield scan
        if self._skipped_scans > MAX_LISTED_SCAN_WARNINGS:
            self.warn(
                f"skipped {self._skipped_scans - MAX_LISTED_SCAN_WARNINGS} more scans "
                "(not listed above)"
            )
        if stamps.dropped:
            self.warn(stamps.summary(len(self)))
        if yielded == 0:
            where = f" on topic {self.info.topic}" if self.info.topic else ""
            # The first scan's reason names the problem (often the same for all of them).
            first = "" if self._first_skipped is None else (
                f" (skipped {self._skipped_scans} of {len(self)}; the first, {self._first_skipped})"
            )
            raise InputError(f"{self.info.path}: no scan{where} has any valid point{first}")

    def _decoded_scans(self) -> Iterator[tuple[str, Scan]]:
        for label, scan in self._raw_scans():
            if len(scan.points) == 0:
                self._warn_skipped(label, "no valid points")
                continue
            yield label, scan


class _StampFilter:
    """Keeps the scans whose stamps strictly increase; counts and describes the others.

    Everything downstream (odometry's motion prediction, deskewing, the per-scan trajectory's
    interpolation between keyframes) needs each scan later than the one before, and a stream
    cannot be re-sorted.  A scan is dropped when its stamp is not later than the last kept
    one (duplicated or decreasing), or when it jumps ahead of its successor while that
    successor follows the kept scans (a lone far-future stamp would otherwise hide every scan
    after it).  One scan of look-ahead is held for the second rule.
    """

    def __init__(self) -> None:
        self.dropped = 0
        self.kinds: dict[str, int] = {}
        self.first: str | None = None

    def _drop(self, label: str, stamp_ns: int, last_ns: int | None, kind: str) -> None:
        self.dropped += 1
        self.kinds[kind] = self.kinds.get(kind, 0) + 1
        if self.first is None:
            after = f" after {last_ns} ns" if last_ns is not None else ""
            self.first = f"the first is {label}, stamp {stamp_ns} ns{after}"

    def ordered(self, scans: Iterator[tuple[str, Scan]]) -> Iterator[tuple[str, Scan]]:
        last: int | None = None
        pending: tuple[str, Scan] | None = None
        for current in scans:
            if pending is not None:
                label, scan = pending
                if last is not None and scan.stamp_ns <= last:
                    kind = "duplicated" if scan.stamp_ns == last else "decreasing"
                    self._drop(label, scan.stamp_ns, last, kind)
                elif (last is None or current[1].stamp_ns > last) and current[1].stamp_ns < scan.stamp_ns:
                    self._drop(label, scan.stamp_ns, last, "ahead of the next scan's")
                else:
                    last = scan.stamp_ns
                    yield pending
            pending = current
        if pending is not None:
            label, scan = pending
            if last is not None and scan.stamp_ns <= last:
                self._drop(label, scan.stamp_ns, last, "duplicated" if scan.stamp_ns == last else "decreasing")
            else:
                yield pending

    def summary(self, total: int) -> str:
        kinds = ", ".join(f"{count} {kind}" for kind, count in self.kinds.items())
        return (
            f"{self.dropped} of {total} messages have duplicated or decreasing stamps "
            f"({kinds}; {self.first}): skipped, scans must come in stamp order"
        )


class ScanWindow(ScanSource):
    """The scans ``start <= index < stop`` (every ``step``-th from ``start``) of another
    source, keeping its indices: to map or query part of a bag (``map build`` /
    ``map relocalize`` ``--start/--stop/--step``)."""

    def __init__(
        self, source: ScanSource, start: int | None = None, stop: int | None = None, step: int | None = None
    ) -> None:
        super().__init__(source.info)
        self.source = source
        self.start = int(start or 0)
        self.stop = None if stop is None else int(stop)
        self.step = int(step or 1)
        if self.start < 0 or self.step < 1 or (self.stop is not None and self.stop <= self.start):
            raise InputError(f"scan range [{self.start}, {self.stop}) step {self.step} is empty or negative")

    def __len__(self) -> int:
        total = len(self.source)
        span = max(0, min(total, self.stop if self.stop is not None else total) - self.start)
        return -(-span // self.step)

    def _raw_scans(self) -> Iterator[tuple[str, Scan]]:
        # Not used: iteration delegates to the wrapped source, which numbers the scans.
        yield from ()

    def __iter__(self) -> Iterator[Scan]:
        yielded = 0
        for scan in self.source:
            if self.stop is not None and scan.index >= self.stop:
                break
            if scan.index >= self.start and (scan.index - self.start) % self.step == 0:
                yielded += 1
                yield scan
        if yielded == 0:
            raise InputError(f"{self.info.path}: no scan in the range [{self.start}, {self.stop})")
