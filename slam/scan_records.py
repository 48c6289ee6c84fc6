"""What a build keeps of every scan it registered, as growing numpy columns.

A build keeps each registered scan's stamp, index, odometry pose, registration constraint and
fit until the end (trajectories, health, degeneracy.csv). Kept as Python objects (a 4x4 array,
a ``ScanConstraint`` with two 3-vectors, tuples, ints), they were some 750 bytes a scan, which
an hour's bag (36,000 scans) turns into 27 MB; as columns of one array each they are ~230
bytes. What is read back is what was appended: the pose bit for bit, ``None`` for a constraint
or fit that was not measured.
"""

from __future__ import annotations

import numpy as np

from slam.odometry.degeneracy import ScanConstraint


class _Column:
    """Rows of one shape and dtype, appended one at a time (capacity doubled as it fills)."""

    def __init__(self, shape: tuple[int, ...], dtype) -> None:
        self._rows = np.empty((64, *shape), dtype=dtype)
        self._count = 0

    def append(self, row) -> None:
        if self._count == len(self._rows):
            grown = np.empty((2 * len(self._rows), *self._rows.shape[1:]), dtype=self._rows.dtype)
            grown[: self._count] = self._rows
            self._rows = grown
        self._rows[self._count] = row
        self._count += 1

    @property
    def rows(self) -> np.ndarray:
        """The rows appended so far (a view: valid until the next append)."""
        return self._rows[: self._count]


class ScanRecords:
    """Per registered scan, in order: stamp (ns), index in its source, odometry pose,
    ``ScanConstraint`` (or None) and (inlier share, guess deviation), each possibly None."""

    def __init__(self) -> None:
        self._stamps = _Column((), np.int64)
        self._indices = _Column((), np.int64)
        self._poses = _Column((4, 4), np.float64)
        # eigenvalues (3), weak direction (3), degenerate (0/1); a row of NaN: no constraint.
        self._constraints = _Column((7,), np.float64)
        self._fits = _Column((2,), np.float64)  # NaN: not measured
        self._fit_known = _Column((2,), np.bool_)

    def __len__(self) -> int:
        return len(self._stamps.rows)

    def append(self, stamp_ns: int, index: int, pose: np.ndarray, constraint: ScanConstraint | None,
               fit: tuple[float | None, float | None]) -> None:
        self._stamps.append(stamp_ns)
        self._indices.append(index)
        self._poses.append(pose)
        if constraint is None:
            self._constraints.append(np.nan)
        else:
            self._constraints.append(np.concatenate([constraint.eigenvalues, constraint.weak_direction,
                                                     [float(constraint.degenerate)]]))
        self._fits.append([np.nan if value is None else value for value in fit])
        self._fit_known.append([value is not None for value in fit])

    @property
    def stamps(self) -> list[int]:
        return self._stamps.rows.tolist()

    @property
    def indices(self) -> list[int]:
        return self._indices.rows.tolist()

    @property
    def poses(self) -> np.ndarray:
        """(N,4,4) odometry poses (a view)."""
        return self._poses.rows

    @property
    def constraints(self) -> list[ScanConstraint | None]:
        return [
            None if np.isnan(row[6]) else ScanConstraint(row[:3].copy(), row[3:6].copy(), bool(row[6]))
            for row in self._constraints.rows
        ]

    @property
    def fits(self) -> list[tuple[float | None, float | None]]:
        return [
            tuple(float(value) if known else None for value, known in zip(row, knowns))
            for row, knowns in zip(self._fits.rows, self._fit_known.rows)
        ]
