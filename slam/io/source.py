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
        if self._skipped_scans <= MAX_LISTED_SCAN_WARNINGS:
            self.warn(f"skipped {label}: {reason}")

    def __iter__(self) -> Iterator[Scan]:
        self._skipped_scans = 0
        yielded = 0
        previous_stamp: int | None = None
        for label, scan in self._raw_scans():
            if len(scan.points) == 0:
                self._warn_skipped(label, "no valid points")
                continue
            if previous_stamp is not None and scan.stamp_ns < previous_stamp:
                # Streaming forbids re-sorting; such a stamp is a recording fault worth seeing.
                self.warn(
                    f"{label} has stamp {scan.stamp_ns} ns, earlier than the scan before it "
                    f"({previous_stamp} ns); scans are delivered in recording order"
                )
            previous_stamp = scan.stamp_ns
            scan.index = yielded
            yielded += 1
            yield scan
        if self._skipped_scans > MAX_LISTED_SCAN_WARNINGS:
            self.warn(
                f"skipped {self._skipped_scans - MAX_LISTED_SCAN_WARNINGS} more scans "
                "(not listed above)"
            )
        if yielded == 0:
            where = f" on topic {self.info.topic}" if self.info.topic else ""
            raise InputError(f"{self.info.path}: no scan{where} has any valid point")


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
