"""A build's per-scan records read back as they were appended."""

from __future__ import annotations

import numpy as np

from slam.odometry.degeneracy import ScanConstraint, scan_constraint
from slam.scan_records import ScanRecords


def test_records_read_back_what_was_appended_past_a_growth() -> None:
    rng = np.random.default_rng(3)
    records, kept = ScanRecords(), []
    for k in range(150):  # more than the first capacity (64): grown twice
        pose = np.eye(4)
        pose[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        pose[:3, 3] = rng.normal(size=3) * 100
        information = rng.normal(size=(6, 6))
        information = information @ information.T
        constraint = None if k % 7 == 0 else scan_constraint(information, pose, 0.05 + (k % 3) * 0.3)
        fit = (None if k % 5 == 0 else float(rng.random()), None if k % 4 == 0 else float(rng.random()))
        records.append(1_700_000_000_000_000_000 + k * 10**8, 3 * k, pose, constraint, fit)
        kept.append((1_700_000_000_000_000_000 + k * 10**8, 3 * k, pose, constraint, fit))
    assert len(records) == 150
    assert records.stamps == [s for s, *_ in kept] and all(type(s) is int for s in records.stamps)
    assert records.indices == [i for _, i, *_ in kept]
    assert np.array_equal(records.poses, np.stack([p for *_, p, _, _ in kept]))
    assert records.fits == [f for *_, f in kept]
    for read, (*_, constraint, _) in zip(records.constraints, kept, strict=True):
        if constraint is None:
            assert read is None
            continue
        assert isinstance(read, ScanConstraint) and read.degenerate == constraint.degenerate
        assert np.array_equal(read.eigenvalues, constraint.eigenvalues)
        assert np.array_equal(read.weak_direction, constraint.weak_direction)
    assert any(c is not None and c.degenerate for c in records.constraints)
    assert any(c is not None and not c.degenerate for c in records.constraints)
