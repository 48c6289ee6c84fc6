"""Rigid-body and point-cloud helpers (conventions in ``slam.types``).

scipy is imported where it is needed, so importing this module (as ``slam.io`` does) loads
no scipy (tests/test_io.py checks what ``import slam.io`` loads).
"""

from __future__ import annotations

import numpy as np


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4,4) pose to (N,3) points."""
    return points @ pose[:3, :3].T + pose[:3, 3]


def yaw_rotation(yaw: float) -> np.ndarray:
    """(4,4) rotation about z by ``yaw`` radians."""
    pose = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    pose[:2, :2] = [[c, -s], [s, c]]
    return pose


def rotation_angle(pose: np.ndarray) -> float:
    """Angle (rad) of the rotation part of a pose."""
    cos = (np.trace(pose[:3, :3]) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """(3,) axis times angle of a (3,3) rotation, in closed form (every scan deskews with one);
    scipy's ``Rotation`` only near a half turn."""
    cos = (np.trace(rotation) - 1.0) / 2.0
    if cos < -0.99:  # near a half turn the antisymmetric part no longer tells the axis
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(rotation).as_rotvec()
    scaled_axis = 0.5 * np.array(
        [rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]]
    )  # sin(angle) * axis
    sin = float(np.linalg.norm(scaled_axis))
    if sin < 1e-12:
        return scaled_axis
    return scaled_axis * (np.arctan2(sin, cos) / sin)


def skew_matrix(vector: np.ndarray) -> np.ndarray:
    """(3,3) [v]x, the cross product with ``vector`` as a matrix: [v]x @ u = v x u."""
    x, y, z = vector
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_matrix(rotation_vector: np.ndarray) -> np.ndarray:
    """(3,3) rotation of an axis-times-angle vector (Rodrigues' formula)."""
    angle = float(np.linalg.norm(rotation_vector))
    rotation = np.eye(3)
    if angle > 1e-12:
        skew = skew_matrix(rotation_vector / angle)
        rotation += np.sin(angle) * skew + (1.0 - np.cos(angle)) * (skew @ skew)
    return rotation


def deskew(points: np.ndarray, times: np.ndarray, delta: np.ndarray, period: float) -> np.ndarray:
    """Move each point to the sensor frame at time 0 (the header stamp).

    ``delta`` is the pose of the sensor at ``period`` seconds after the stamp expressed in
    the frame at the stamp (constant-velocity model); a point taken at time ``t`` was seen
    from ``delta^(t / period)`` — the same motion as ``scaled_motion``, applied with
    Rodrigues' formula to the points directly, without one 3x3 matrix per point.
    """
    if period <= 0 or len(points) == 0:
        return points
    fractions = np.asarray(times, dtype=np.float64) / period
    shifted = np.outer(fractions, delta[:3, 3])
    rotvec = rotation_vector(delta[:3, :3])
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return points + shifted
    axis = rotvec / angle
    skew = skew_matrix(axis)
    theta = fractions * angle
    cos, sin = np.cos(theta)[:, None], np.sin(theta)[:, None]
    along = np.outer(points @ axis, axis)
    return points * cos + (points @ skew.T) * sin + along * (1.0 - cos) + shifted


def scaled_motion(motion: np.ndarray, fraction: float) -> np.ndarray:
    """The (4,4) pose ``motion^fraction`` of a constant-velocity motion (first-order in
    translation: exact enough for the few centimetres a sweep covers)."""
    scaled = np.eye(4)
    scaled[:3, :3] = rotation_matrix(rotation_vector(motion[:3, :3]) * fraction)
    scaled[:3, 3] = fraction * motion[:3, 3]
    return scaled


class MotionModel:
    """Per-sweep motion for deskewing, averaged over the last few scans.

    Deskewing with the last scan-to-scan delta alone feeds registration errors straight
    back into the next deskew: an error of the delta shifts the deskewed cloud by half of it,
    registration answers with the opposite shift, and the loop oscillates with growing
    amplitude along weakly constrained directions (orchard rows). Averaging the velocity over
    ``window`` scans damps that loop.
    """

    def __init__(self, window: int = 4) -> None:
        self.window = window
        self._stamps: list[int] = []
        self._poses: list[np.ndarray] = []

    def update(self, stamp_ns: int, pose: np.ndarray) -> None:
        self._stamps.append(stamp_ns)
        self._poses.append(pose.copy())
        if len(self._poses) > self.window + 1:
            self._stamps.pop(0)
            self._poses.pop(0)

    def delta(self, period: float) -> np.ndarray | None:
        """Motion over ``period`` seconds at the recent average velocity (None before 2 scans)."""
        if len(self._poses) < 2:
            return None
        span = (self._stamps[-1] - self._stamps[0]) * 1e-9
        if span <= 0:
            return None
        motion = np.linalg.inv(self._poses[0]) @ self._poses[-1]
        return scaled_motion(motion, period / span)


def interpolate_poses(
    stamps: np.ndarray, poses: np.ndarray, query_stamps: np.ndarray
) -> np.ndarray:
    """Poses at ``query_stamps`` by slerp/lerp between the given ones (clamped at the ends)."""
    stamps = np.asarray(stamps, dtype=np.float64)
    query = np.clip(np.asarray(query_stamps, dtype=np.float64), stamps[0], stamps[-1])
    out = np.tile(np.eye(4), (len(query), 1, 1))
    if len(stamps) == 1:
        out[:] = poses[0]
        return out
    from scipy.spatial.transform import Rotation, Slerp

    slerp = Slerp(stamps, Rotation.from_matrix(poses[:, :3, :3]))
    out[:, :3, :3] = slerp(query).as_matrix()
    for axis in range(3):
        out[:, axis, 3] = np.interp(query, stamps, poses[:, axis, 3])
    return out


def _voxel_groups(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Point indices grouped by voxel, each group in input order, and where each group starts."""
    # Column by column: each axis is reduced as one contiguous array, not across the rows
    # of an (N,3) array.
    columns = []
    for axis in range(3):
        cell = np.floor(points[:, axis] * (1.0 / voxel_size))
        cell -= cell.min()
        columns.append(cell.astype(np.int64))
    axis_bits = [int(column.max()).bit_length() for column in columns]
    index_bits = (len(points) - 1).bit_length()
    if sum(axis_bits) + index_bits <= 63:
        # Cell and point index packed into one int64: a plain sort of the values (no
        # argsort's indirection) groups the voxels, each in input order, its first point at
        # its head.
        packed = columns[0]
        for axis in (1, 2):
            packed <<= axis_bits[axis]
            packed |= columns[axis]
        packed <<= index_bits
        packed |= np.arange(len(points), dtype=np.int64)
        packed.sort()
        voxel = packed >> index_bits
        order = packed & ((1 << index_bits) - 1)
    else:  # more cells and points than 63 bits address: a (slower) unique over the cells
        voxel = np.unique(np.stack(columns, axis=1), axis=0, return_inverse=True)[1].ravel()
        order = np.argsort(voxel, kind="stable")
        voxel = voxel[order]
    heads = np.empty(len(voxel), dtype=bool)
    heads[0] = True
    np.not_equal(voxel[1:], voxel[:-1], out=heads[1:])
    return order, np.flatnonzero(heads)


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N,) int64 key of each point's voxel on the absolute grid, so that keys of different
    calls compare (``voxel_downsample``'s are relative to each call's points). Keys repeat
    every 2^21 cells per axis (524 km at 0.25 m): unique within any smaller region."""
    mask = (1 << 21) - 1
    keys = np.zeros(len(points), dtype=np.int64)
    for axis in range(3):
        keys <<= 21
        keys |= np.floor(points[:, axis] * (1.0 / voxel_size)).astype(np.int64) & mask
    return keys


def voxel_downsample(
    points: np.ndarray, voxel_size: float, *attributes: np.ndarray | None
) -> tuple[np.ndarray, ...]:
    """Keep the first point (in input order) of each voxel, as KISS-ICP keeps one, with its
    attributes; the kept points stay in input order.

    Returns ``(points, *attributes)``; ``None`` attributes stay ``None``.
    """
    if len(points) == 0:
        return (points, *attributes)
    order, starts = _voxel_groups(points, voxel_size)
    kept = np.sort(order[starts])
    # take() copies whole rows, where [kept] goes through numpy's general fancy indexing.
    return (points.take(kept, axis=0), *(None if a is None else a.take(kept, axis=0) for a in attributes))


def voxel_centroids(
    points: np.ndarray, voxel_size: float, *attributes: np.ndarray | None
) -> tuple[np.ndarray, ...]:
    """The mean point of each voxel, with the mean of each attribute: less noisy than one
    kept point, which registration notices."""
    if len(points) == 0:
        return (points, *attributes)
    order, starts = _voxel_groups(points, voxel_size)
    counts = np.diff(starts, append=len(order)).astype(np.float64)
    # Sums by each point's voxel number: bincount reads the columns where they lie instead of
    # first gathering every point into voxel order (the same sums).
    sorted_voxel = np.zeros(len(order), dtype=np.intp)
    sorted_voxel[starts[1:]] = 1
    np.cumsum(sorted_voxel, out=sorted_voxel)
    voxel = np.empty_like(sorted_voxel)
    voxel[order] = sorted_voxel

    def mean(values: np.ndarray) -> np.ndarray:
        return np.bincount(voxel, weights=values, minlength=len(starts)) / counts

    means = [np.stack([mean(points[:, axis]) for axis in range(3)], axis=1)]
    means += [None if a is None else mean(a) for a in attributes]
    return tuple(means)


def squared_norms(points: np.ndarray) -> np.ndarray:
    """(N,) squared distance of each point to the origin, summed column by column: three
    whole-column products, not a reduction across the rows (``einsum``, a row-wise ``norm``)."""
    squared = points[:, 0] * points[:, 0]
    squared += points[:, 1] * points[:, 1]
    squared += points[:, 2] * points[:, 2]
    return squared


def crop_range(
    points: np.ndarray, max_range: float, *attributes: np.ndarray | None, min_range: float = 0.0
) -> tuple[np.ndarray, ...]:
    """Keep the points whose distance to the origin lies in [min_range, max_range] (the
    arrays given, not copies, when that is all of them)."""
    squared = squared_norms(points)
    keep = squared <= max_range * max_range
    if min_range > 0:
        keep &= squared >= min_range * min_range
    if keep.all():  # the common case, where copying every array was most of the cost
        return (points, *attributes)
    # Rows taken by index (as in voxel_downsample), not by a boolean mask over the rows of an
    # (N,3) array.
    kept = np.flatnonzero(keep)
    return (points.take(kept, axis=0), *(None if a is None else a.take(kept, axis=0) for a in attributes))
