"""The floor each keyframe sees: a plane fitted to its own scans' points below the sensor (its
segments: the metre of travel up to the next keyframe, not the place's many metres, whose
odometry drift would tilt the floor), for the pose graph's floor factors (``graph.floor:
flat``, ``slam.graph.FloorPlane``)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from slam.graph import FloorPlane
from slam.keyframes import Segment
from slam.types import Keyframe

FLOOR_RADIUS_M = 6.0  # the floor near the sensor: the least bent by odometry drift in the place
MIN_FLOOR_POINTS = 30  # a build keeps places at the verification voxel (0.4 m indoors): sparse floors
MAX_TILT_DEG = 35.0  # from the expected up: a steeper plane is a wall or a ramp, not this floor


def fit_floor(points: np.ndarray, expected_up: np.ndarray, seed: int = 0) -> tuple[np.ndarray, float] | None:
    """(unit normal pointing up, sensor height above it) of the floor in ``points`` (sensor
    frame), or None: RANSAC over the points near the sensor and below it, refined by least
    squares on the inliers."""
    up = np.asarray(expected_up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    height = points @ up
    horizontal = np.linalg.norm(points - height[:, None] * up, axis=1)
    candidates = points[(height < -0.2) & (horizontal < FLOOR_RADIUS_M)]
    if len(candidates) < MIN_FLOOR_POINTS:
        return None
    rng = np.random.default_rng(seed)
    best, best_count = None, 0
    for _ in range(100):
        a, b, c = candidates[rng.choice(len(candidates), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        length = np.linalg.norm(normal)
        if length < 1e-9:
            continue
        normal /= length
        if normal @ up < 0:
            normal = -normal
        if np.degrees(np.arccos(np.clip(normal @ up, -1, 1))) > MAX_TILT_DEG:
            continue
        count = int(np.sum(np.abs((candidates - a) @ normal) < 0.05))
        if count > best_count:
            best, best_count = (normal, a), count
    if best is None or best_count < MIN_FLOOR_POINTS:
        return None
    normal, a = best
    inliers = candidates[np.abs((candidates - a) @ normal) < 0.05]
    centre = inliers.mean(axis=0)
    normal = np.linalg.svd(inliers - centre)[2][-1]
    if normal @ up < 0:
        normal = -normal
    sensor_height = float(-(centre @ normal))
    return (normal, sensor_height) if sensor_height > 0 else None


MAX_REFERENCE_KEYFRAME = 5  # the reference floor: one of the first keyframes, or none


def floor_planes(keyframes: Sequence[Keyframe], poses: np.ndarray, segments: Sequence[Segment]) -> list[FloorPlane]:
    """The floor of every keyframe whose place shows one; the first of them (the reference,
    one of the first ``MAX_REFERENCE_KEYFRAME`` keyframes, or no planes at all) first. The
    expected up is the first keyframe's sensor z, carried to the others by their (odometry)
    ``poses``."""
    own: dict[int, list[np.ndarray]] = {}
    for segment in segments:
        own.setdefault(segment.keyframe_id, []).append(np.asarray(segment.points, dtype=np.float64))
    planes: list[FloorPlane] = []
    reference_up = None
    for i, keyframe in enumerate(keyframes):
        if reference_up is None:
            expected = np.array([0.0, 0.0, 1.0])
        else:
            expected = poses[i, :3, :3].T @ reference_up
        points = own.get(keyframe.id)
        fit = fit_floor(np.concatenate(points), expected, seed=i) if points else None
        if fit is None:
            if reference_up is None and i + 1 >= MAX_REFERENCE_KEYFRAME:
                return []
            continue
        normal, height = fit
        if reference_up is None:
            reference_up = poses[i, :3, :3] @ normal
        planes.append(FloorPlane(i, normal, height))
    return planes
