"""Keyframes and their clouds.

Every scan belongs to the *segment* of the latest keyframe: the scans from that keyframe up to
the next one, merged in the keyframe's frame at the map voxel size. Segments are what the map
is made of (each moves rigidly with its keyframe's corrected pose), and a keyframe's *place*
(what recognizers describe and ICP verifies) is the segments of the last ``place_length``
metres of travel, re-expressed in its frame and voxelized at the place voxel size (kept
ready, one point per place voxel in the map frame, by ``RecentPlacePoints``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from slam.config import KeyframeConfig
from slam.geometry import crop_range, rotation_angle, transform_points, voxel_downsample, voxel_keys
from slam.types import Keyframe
from slam.types import Place

if TYPE_CHECKING:
    from slam.odometry import Sweep
    from slam.cloud_files import SegmentFiles


@dataclass
class Segment:
    keyframe_id: int
    points: np.ndarray  # (M,3) float32, keyframe frame, map voxel size
    intensity: np.ndarray | None  # (M,) float32


class RecentPlacePoints:
    """The segments of the last ``length`` metres of travel at the place voxel, in the map
    (odometry) frame, one point per voxel: each voxel remembers the travel of the newest
    segment that saw it and is forgotten once that is ``length`` behind. A place is then one
    transform and one voxel filter of these, instead of both over every recent segment (which
    see the same scene again and again: most of the keyframes' time)."""

    def __init__(self, voxel_size: float, length: float) -> None:
        self.voxel_size = voxel_size
        self.length = length
        self._keys = np.empty(0, dtype=np.int64)
        self._points = np.empty((0, 3))
        self._intensity: np.ndarray | None = np.empty(0, dtype=np.float32)
        self._travel = np.empty(0)

    def add(self, points: np.ndarray, intensity: np.ndarray | None, travel: float) -> None:
        """Points (map frame) of a segment whose keyframe is ``travel`` metres along."""
        keep = np.flatnonzero(self._travel >= travel - self.length)
        # The new points first: a voxel seen again takes the newer point and travel.
        keys = np.concatenate([voxel_keys(points, self.voxel_size), self._keys[keep]])
        _, first = np.unique(keys, return_index=True)
        self._keys = keys[first]
        # take() copies whole rows, where [rows] goes through numpy's general fancy indexing.
        self._points = np.concatenate([points, self._points.take(keep, axis=0)]).take(first, axis=0)
        self._travel = np.concatenate([np.full(len(points), travel), self._travel[keep]])[first]
        if intensity is None or self._intensity is None:
            self._intensity = None  # as a merged place: intensity only where every part has it
        else:
            self._intensity = np.concatenate([intensity, self._intensity[keep]])[first]

    def within(self, travel: float) -> tuple[np.ndarray, np.ndarray | None]:
        """(points, intensity) of the voxels seen within ``length`` metres before ``travel``."""
        keep = np.flatnonzero(self._travel >= travel - self.length)
        return self._points.take(keep, axis=0), None if self._intensity is None else self._intensity[keep]


def place_scan_windows(keyframes: Sequence[Keyframe], place_length: float) -> list[tuple[int, int]]:
    """(first, last) input scan indices of the scans each keyframe's place is made of: its
    own scan and the segments of the keyframes at most ``place_length`` metres of travel
    before it (``KeyframeTracker._place``), each segment its keyframe's scan up to the next
    keyframe's. Keyframes in order of travel, as the tracker makes them."""
    travel = np.array([keyframe.travel for keyframe in keyframes])
    first = np.searchsorted(travel, travel - place_length, side="left")
    return [(int(keyframes[int(j)].scan_index), int(keyframe.scan_index)) for j, keyframe in zip(first, keyframes)]


def _merge(parts: list[tuple[np.ndarray, np.ndarray | None]], voxel: float):
    points = np.concatenate([p for p, _ in parts])
    if any(i is None for _, i in parts):
        intensity = None
    else:
        intensity = np.concatenate([i for _, i in parts])
    return voxel_downsample(points, voxel, intensity)


class KeyframeTracker:
    """Decides keyframes from odometry poses and builds their segments and places."""

    def __init__(
        self, config: KeyframeConfig, map_voxel_size: float, segments: list[Segment] | SegmentFiles | None = None,
    ) -> None:
        """``segments``: where the closed segments are appended (default a list in memory;
        `map build` passes ``slam.cloud_files.SegmentFiles``, which keeps them on disk)."""
        self.config = config
        self.map_voxel_size = map_voxel_size
        self.keyframes: list[Keyframe] = []
        self.segments: list[Segment] | SegmentFiles = [] if segments is None else segments
        self.travel = 0.0
        self._last_pose: np.ndarray | None = None
        self._pending: list[tuple[np.ndarray, np.ndarray | None]] = []
        self._recent = RecentPlacePoints(config.place_voxel_size, config.place_length)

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
        owner = self.keyframes[-1]
        place_points, place_intensity = voxel_downsample(points, self.config.place_voxel_size, intensity)
        self._recent.add(transform_points(owner.pose, place_points), place_intensity, owner.travel)
        # Stored as float32 (millimetres at 100 m): the segments of a long bag are the largest
        # thing a build makes (it keeps them on disk: SegmentFiles), and they are moved back
        # to float64 whenever they are used.
        self.segments.append(
            Segment(owner.id, points.astype(np.float32), None if intensity is None else intensity.astype(np.float32))
        )
        self._pending = []

    def _place(self, keyframe_id: int, stamp_ns: int, pose: np.ndarray, scan_index: int,
               points: np.ndarray, intensity: np.ndarray | None) -> Place:
        recent_points, recent_intensity = self._recent.within(self.travel)
        parts = [(points, intensity), (transform_points(np.linalg.inv(pose), recent_points), recent_intensity)]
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

    @property
    def sweep_voxel_size(self) -> float:
        """The finest voxel this tracker keeps (segments at the map voxel, places at the place
        voxel): a sweep is deskewed at that sample (``Sweep.deskewed_sample``)."""
        return min(self.map_voxel_size, self.config.place_voxel_size)

    def add_sweep(self, scan_index: int, stamp_ns: int, pose: np.ndarray, sweep: Sweep) -> Keyframe | None:
        """``add_scan`` for an odometry sweep, deskewed at ``sweep_voxel_size`` instead of
        point by point."""
        return self.add_scan(scan_index, stamp_ns, pose, *sweep.deskewed_sample(self.sweep_voxel_size))

    def finish(self) -> None:
        """Close the last segment (call once, after the last scan)."""
        self._close_segment()
