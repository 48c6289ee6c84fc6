"""Trajectory files (TUM format) and pose helpers shared by every stage."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from slam.errors import InputError


def poses_to_tum_rows(stamps_ns: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(K,) ns stamps and (K,4,4) poses -> (K,8) rows ``t x y z qx qy qz qw``."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    return np.column_stack([np.asarray(stamps_ns, dtype=np.float64) * 1e-9, poses[:, :3, 3], quats])


def write_tum(path: str | Path, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
    """Write a TUM trajectory (readable by evo: ``evo_ape tum GT EST``)."""
    rows = poses_to_tum_rows(stamps_ns, poses)
    with open(path, "w") as f:
        f.write("# timestamp x y z qx qy qz qw\n")
        for stamp_ns, row in zip(np.asarray(stamps_ns, dtype=np.int64), rows):
            # Seconds written from the integer nanoseconds: a float64 of ~1.7e9 s keeps
            # only ~0.2 us.
            f.write(f"{stamp_ns // 10**9}.{stamp_ns % 10**9:09d} " + " ".join(f"{v:.9f}" for v in row[1:]) + "\n")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory -> (stamps_ns (K,) int64, poses (K,4,4))."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"trajectory file not found: {path}")
    try:
        rows = np.loadtxt(path, comments="#", ndmin=2)
    except ValueError as exc:
        raise InputError(f"{path} is not a TUM trajectory (t x y z qx qy qz qw): {exc}") from None
    if rows.size == 0 or rows.shape[1] != 8:
        raise InputError(f"{path} is not a TUM trajectory: expected 8 columns per line")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    poses[:, :3, 3] = rows[:, 1:4]
    stamps_ns = np.round(rows[:, 0] * 1e9).astype(np.int64)
    return stamps_ns, poses
