"""The corrected outputs: per-scan trajectory and the map cloud."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from slam.geometry import interpolate_poses, transform_points, voxel_downsample
from slam.keyframes import Segment


def correct_scan_poses(
    scan_stamps_ns: np.ndarray,
    scan_poses: np.ndarray,
    keyframe_stamps_ns: np.ndarray,
    keyframe_odometry: np.ndarray,
    keyframe_optimized: np.ndarray,
) -> np.ndarray:
    """Apply to every scan the correction of its keyframes, interpolated in time.

    The correction of keyframe k is ``optimized_k @ inv(odometry_k)`` (a map-frame transform);
    a scan between two keyframes gets the slerp/lerp of their corrections.
    """
    corrections = keyframe_optimized @ np.linalg.inv(keyframe_odometry)
    relative_time = (np.asarray(keyframe_stamps_ns) - keyframe_stamps_ns[0]) * 1e-9
    scan_time = (np.asarray(scan_stamps_ns) - keyframe_stamps_ns[0]) * 1e-9
    return interpolate_poses(relative_time, corrections, scan_time) @ scan_poses


def assemble_map(
    segments: Sequence[Segment], keyframe_poses: np.ndarray, voxel_size: float,
    chunk_points: int = 500_000,
) -> tuple[np.ndarray, np.ndarray | None]:
    """All segments moved by their keyframes' poses, merged at ``voxel_size``.

    Merged a chunk of about ``chunk_points`` at a time into the map so far: concatenating
    every segment first (8 M float64 points on an orchard bag) was the build's peak memory.
    Keeping one point per voxel of each chunk and then of the union keeps one per voxel of
    the whole, so the result is the same.
    """
    if not segments:
        return np.empty((0, 3)), None
    has_intensity = all(s.intensity is not None for s in segments)
    points, intensity = np.empty((0, 3)), (np.empty(0, np.float32) if has_intensity else None)
    for chunk in _chunks(segments, chunk_points):
        moved = [transform_points(keyframe_poses[s.keyframe_id], s.points.astype(np.float64)) for s in chunk]
        points = np.concatenate([points, *moved])
        if has_intensity:
            intensity = np.concatenate([intensity, *(s.intensity for s in chunk)])
        points, intensity = voxel_downsample(points, voxel_size, intensity)
    return points, intensity


def _chunks(segments: Sequence[Segment], chunk_points: int):
    """Consecutive runs of segments holding about ``chunk_points`` points each."""
    chunk, size = [], 0
    for segment in segments:
        chunk.append(segment)
        size += len(segment.points)
        if size >= chunk_points:
            yield chunk
            chunk, size = [], 0
    if chunk:
        yield chunk


def write_ply(path: str | Path, points: np.ndarray, intensity: np.ndarray | None) -> None:
    """Binary PLY with float x y z and, when known, a float ``intensity`` property."""
    import open3d as o3d

    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))
    if intensity is not None:
        cloud.point["intensity"] = o3d.core.Tensor(np.asarray(intensity, dtype=np.float32).reshape(-1, 1))
    if not o3d.t.io.write_point_cloud(str(path), cloud, write_ascii=False):
        raise OSError(f"could not write {path}")
