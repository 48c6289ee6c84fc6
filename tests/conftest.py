"""Shared fixtures: where the real data lives, and small real inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = REPO.parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data() -> Path:
    assert REAL_DATA.is_dir(), f"real test data missing: {REAL_DATA} (see ../shared/data/README.md)"
    return REAL_DATA


@pytest.fixture(scope="session")
def kitti_scan(real_data: Path) -> np.ndarray:
    """A real HDL-64E scan (KITTI 00, frame 0) as (N,3) float64."""
    raw = np.fromfile(real_data / "kitti00_frames" / "consecutive" / "000000.bin", dtype=np.float32)
    return raw.reshape(-1, 4)[:, :3].astype(np.float64)
