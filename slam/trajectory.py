"""Trajectory files (TUM format) and pose helpers shared by every stage."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slam.errors import InputError


def poses_to_tum_rows(stamps_ns: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(K,) ns stamps and (K,4,4) poses -> (K,8) rows ``t x y z qx qy qz qw``."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    from scipy.spatial.transform import Rotation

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


def _numeric_rows(path: Path, columns: int, what: str) -> np.ndarray:
    """The file's rows of ``columns`` numbers; a one-line InputError naming ``what`` otherwise."""
    if not path.is_file():
        raise InputError(f"trajectory file not found: {path}")
    try:
        rows = np.loadtxt(path, comments="#", ndmin=2, encoding="latin-1")
    except ValueError as exc:
        raise InputError(f"{path} is not {what}: {exc}") from None
    if rows.size == 0 or rows.shape[1] != columns:
        raise InputError(f"{path} is not {what}: expected {columns} columns per line")
    bad = np.flatnonzero(~np.isfinite(rows).all(axis=1))
    if len(bad):
        raise InputError(f"{path}: {len(bad)} of its {len(rows)} poses hold non-finite values (the first is pose {bad[0]})")
    return rows


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory -> (stamps_ns (K,) int64, poses (K,4,4))."""
    path = Path(path)
    rows = _numeric_rows(path, 8, "a TUM trajectory (t x y z qx qy qz qw)")
    zero = np.flatnonzero(np.linalg.norm(rows[:, 4:8], axis=1) < 1e-12)
    if len(zero):
        raise InputError(f"{path}: {len(zero)} of its poses have a zero quaternion (the first is pose {zero[0]})")
    if np.abs(rows[:, 0]).max() >= 9.2e9:
        raise InputError(f"{path}: stamps beyond year 2262 (int64 nanoseconds) are not times")
    stamps_ns = np.round(rows[:, 0] * 1e9).astype(np.int64)
    return stamps_ns, tum_rows_to_poses(rows)


def tum_rows_to_poses(rows: np.ndarray) -> np.ndarray:
    """(K,8) rows ``t x y z qx qy qz qw`` -> (K,4,4) poses (the inverse of poses_to_tum_rows)."""
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    from scipy.spatial.transform import Rotation

    poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    poses[:, :3, 3] = rows[:, 1:4]
    return poses


KITTI_ROTATION_TOLERANCE = 1e-2  # largest |R^T R - I| entry of a rotation printed to a few digits


def read_kitti(path: str | Path, times: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a KITTI pose file (12 numbers a line: the 3x4 pose row by row) -> (stamps_ns, poses).

    KITTI poses carry no stamps: they come from ``times`` (one second value a line, as in
    the odometry benchmark's ``times.txt``), from a ``times.txt`` beside the file, or else
    are the pose index in seconds, so two KITTI files associate pose by pose.
    """
    path = Path(path)
    rows = _numeric_rows(path, 12, "a KITTI pose file (12 numbers a line)")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    # Printed rotations are orthonormal to their digits; a block far from it is not a pose.
    rotations = poses[:, :3, :3]
    deviation = np.abs(np.swapaxes(rotations, 1, 2) @ rotations - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((deviation > KITTI_ROTATION_TOLERANCE) | (np.linalg.det(rotations) <= 0))
    if len(bad):
        raise InputError(f"{path}: {len(bad)} of its {len(poses)} poses have a 3x3 block that is not a rotation (the first is pose {bad[0]})")
    times_path = Path(times) if times is not None else path.with_name("times.txt")
    if times is not None or times_path.is_file():
        try:
            seconds = np.loadtxt(times_path, comments="#", ndmin=1, encoding="latin-1").reshape(-1)
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read the KITTI times {times_path}: {exc}") from None
        if not (np.isfinite(seconds).all() and np.abs(seconds).max(initial=0) < 9.2e9):
            raise InputError(f"{times_path}: stamps that are not finite or beyond year 2262")
        if len(seconds) != len(poses):
            raise InputError(f"{times_path} has {len(seconds)} stamps for {len(poses)} poses in {path}")
    else:
        seconds = np.arange(len(poses), dtype=np.float64)
    return np.round(seconds * 1e9).astype(np.int64), poses


def read_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM (8 columns) or KITTI (12 columns) trajectory, told apart by its column count."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"trajectory file not found: {path}")
    with open(path, encoding="latin-1") as f:  # any bytes: a binary file fails on its columns
        first = next((line for line in f if line.strip() and not line.lstrip().startswith("#")), "")
    columns = len(first.split())
    if columns == 12:
        return read_kitti(path)
    if columns == 8:
        return read_tum(path)
    raise InputError(f"{path}: neither TUM (8 columns) nor KITTI (12 columns), found {columns}")
