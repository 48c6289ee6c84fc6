"""Keyframes and their clouds.

Every scan belongs to the *segment* of the latest keyframe: the scans from that keyframe up to
the next one, merged in the keyframe's frame at the map voxel size. Segments are what the map
is made of (each moves rigidly with its keyframe's corrected pose), and a keyframe's *place*
(what recognizers describe and ICP verifies) is the segments of the last ``place_length``
metres of travel, re-expressed in its frame and voxelized at the place voxel size.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from slam.config import KeyframeConfig
from slam.geometry import crop_range, rotation_angle, transform_points, voxel_downsample
from slam.loops import Keyframe
from slam.types import Place

if TYPE_CHECKING:
    from slam.odometry import Sweep


@dataclass
class Segment:
    keyframe_id: int
    points: np.ndarray  # (M,3) float32, keyframe frame, map voxel size
    intensity: np.ndarray | None  # (M,) float32
    # The same thinned to the place voxel: places are rebuilt from these at every keyframe.
    place_points: np.ndarray  # (P,3) float32
    place_intensity: np.ndarray | None  # (P,) float32


def _merge(parts: list[tuple[np.ndarray, np.ndarray | None]], voxel: float):
    points = np.concatenate([p for p, _ in parts])
    if any(i is None for _, i in parts):
        intensity = None
    else:
        intensity = np.concatenate([i for _, i in parts])
    return voxel_downsample(points, voxel, intensity)


class KeyframeTracker:
    """Decides keyframes from odometry poses and builds their segments and places."""

    def __init__(self, config: KeyframeConfig, map_voxel_size: float) -> None:
        self.config = config
        self.map_voxel_size = map_voxel_size
        self.keyframes: list[Keyframe] = []
        self.segments: list[Segment] = []
        self.travel = 0.0
        self._last_pose: np.ndarray | None = None
        self._pending: list[tuple[np.ndarray, np.ndarray | None]] = []

    def _is_new_keyframe(self, pose: np.ndarray) -> bool:
        if not self.keyframes:
            return True
        last = self.keyframes[-1]
        relative = np.linalg.inv(last.pose) @ pose
        return (
            self.travel - last.travel >= self.config.distance
            or np.degrees(rotation_angle(relative)) >= self.config.rotation_deg
        )

    def _close_segment(self) -> None:
        if not self._pending:
            return
        points, intensity = _merge(self._pending, self.map_voxel_size)
        place_points, place_intensity = voxel_downsample(points, self.config.place_voxel_size, intensity)
        # Stored as float32 (millimetres at 100 m): the segments of a long bag are most of the
        # build's memory, and they are moved back to float64 whenever they are used.
        self.segments.append(
            Segment(
                self.keyframes[-1].id,
                points.astype(np.float32),
                None if intensity is None else intensity.astype(np.float32),
                place_points.astype(np.float32),
                None if place_intensity is None else place_intensity.astype(np.float32),
            )
        )
        self._pending = []

    def _place(self, keyframe_id: int, stamp_ns: int, pose: np.ndarray, scan_index: int,
               points: np.ndarray, intensity: np.ndarray | None) -> Place:
        parts = [(points, intensity)]
        inverse = np.linalg.inv(pose)
        for segment in reversed(self.segments):
            owner = self.keyframes[segment.keyframe_id]
            if self.travel - owner.travel > self.config.place_length:
                break
            relative = inverse @ owner.pose
            parts.append((transform_points(relative, segment.place_points.astype(np.float64)), segment.place_intensity))
        merged_points, merged_intensity = _merge(parts, self.config.place_voxel_size)
        merged_points, merged_intensity = crop_range(
            merged_points, self.config.place_max_range, merged_intensity
        )
        return Place(
            keyframe_id=keyframe_id, stamp_ns=stamp_ns, points=merged_points,
            intensity=merged_intensity, scan_indices=[scan_index],
        )

    def add_scan(
        self, scan_index: int, stamp_ns: int, pose: np.ndarray, points: np.ndarray,
        intensity: np.ndarray | None,
    ) -> Keyframe | None:
        """Add a registered scan (points in its own frame); returns the keyframe it starts, if any."""
        if self._last_pose is not None:
            self.travel += float(np.linalg.norm(pose[:3, 3] - self._last_pose[:3, 3]))
        self._last_pose = pose
        keyframe = None
        if self._is_new_keyframe(pose):
            self._close_segment()
            keyframe_id = len(self.keyframes)
            place = self._place(keyframe_id, stamp_ns, pose, scan_index, points, intensity)
            keyframe = Keyframe(
                id=keyframe_id, scan_index=scan_index, stamp_ns=stamp_ns, pose=pose.copy(),
                travel=self.travel, place=place,
            )
            self.keyframes.append(keyframe)
            self._pending.append((points, intensity))
        else:
            relative = np.linalg.inv(self.keyframes[-1].pose) @ pose
            self._pending.append((transform_points(relative, points), intensity))
            if len(self._pending) >= 10:
                # A robot standing still would otherwise pile up full scans until it moves.
                self._pending = [_merge(self._pending, self.map_voxel_size)]
        return keyframe

    def add_sweep(self, scan_index: int, stamp_ns: int, pose: np.ndarray, sweep: Sweep) -> Keyframe | None:
        """``add_scan`` for an odometry sweep, deskewed at the finest voxel this tracker keeps
        (segments at the map voxel, places at the place voxel) instead of point by point."""
        voxel = min(self.map_voxel_size, self.config.place_voxel_size)
        return self.add_scan(scan_index, stamp_ns, pose, *sweep.deskewed_sample(voxel))

    def finish(self) -> None:
        """Close the last segment (call once, after the last scan)."""
        self._close_segment()
