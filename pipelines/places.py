"""Places of a recorded session at known poses.

The places are the ones `map build` would describe — scans cropped and deskewed by
``slam.odometry.SweepPreparer``, keyframes and place clouds from ``slam.keyframes.KeyframeTracker``
with the same config — except that each scan's pose comes from a trajectory file (ground
truth, or a reference such as an optimized trajectory) interpolated at its header stamp,
instead of from odometry. Recognition evaluation, the MSCD layer calibration and the training
of learned recognizers all start from these places, whose reference positions say which
places are the same.

The pose file must hold *sensor* poses (the bag's point frame) for the place clouds to be
assembled right; a fixed offset of a few centimetres (an IMU frame) is harmless. The positions
used to decide which places match are the file's, in the file's frame. A ``ground_truth.tum``
written by ``map simulate`` is in the frame of that session's first scan, so it is moved into
the simulated world's frame (``world.json`` beside it): two simulated sessions of one layout then
share a frame, as their positions must for a cross-session evaluation.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slam.config import LoopmapConfig
from slam.errors import InputError
from slam.types import Place

SIMULATED_GROUND_TRUTH = "ground_truth.tum"
SIMULATED_WORLD = "world.json"


@dataclass
class ReferencePoses:
    """A trajectory that places take their poses from: ``(K,) ns`` stamps, ``(K,4,4)`` poses."""

    stamps_ns: np.ndarray
    poses: np.ndarray
    path: Path
    frame: str  # what the poses are expressed in, for reports

    @property
    def span_s(self) -> tuple[float, float]:
        return float(self.stamps_ns[0]) * 1e-9, float(self.stamps_ns[-1]) * 1e-9


def read_reference_poses(path: str | Path) -> ReferencePoses:
    """Read a TUM trajectory; a simulator ground truth is moved to its world frame (see module doc)."""
    from slam.trajectory import read_tum

    path = Path(path)
    stamps_ns, poses = read_tum(path)
    order = np.argsort(stamps_ns, kind="stable")
    stamps_ns, poses = stamps_ns[order], poses[order]
    if len(np.unique(stamps_ns)) != len(stamps_ns):
        raise InputError(f"{path}: several poses share a stamp")
    frame = "file"
    world_file = path.parent / SIMULATED_WORLD
    if path.name == SIMULATED_GROUND_TRUTH and world_file.is_file():
        try:
            first = np.asarray(json.loads(world_file.read_text())["first_scan_world_pose"], dtype=np.float64)
        except (ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{world_file}: no usable first_scan_world_pose ({exc})") from None
        if first.shape != (4, 4):
            raise InputError(f"{world_file}: first_scan_world_pose is not a 4x4 matrix")
        poses = first @ poses
        frame = f"simulated world ({SIMULATED_WORLD})"
    return ReferencePoses(stamps_ns, poses, path, frame)


@dataclass
class PlaceSample:
    """A keyframe's place with its reference pose (sensor -> reference frame)."""

    keyframe_id: int
    stamp_ns: int
    pose: np.ndarray
    travel: float  # metres along the reference trajectory since the first used scan
    place: Place

    @property
    def position(self) -> np.ndarray:
        return self.pose[:3, 3]


@dataclass
class SamplingCounts:
    """What happened to the scans of the bag while sampling places."""

    scans: int = 0
    used: int = 0
    too_few_points: int = 0
    outside_poses: int = 0  # before/after the pose file, or in a gap of it
    keyframes: int = 0
    warnings: list[str] = field(default_factory=list)


class PlaceSampler:
    """Iterate the places of ``bag`` at the poses of ``reference``: each iteration is one
    streaming pass over the bag, and a place cloud lives only as long as the caller keeps it.

    A scan is used when the reference has poses on both sides of its stamp no more than
    ``max_pose_gap_s`` away (or one within ``end_tolerance_s`` at the ends, where stamps are
    rounded by the TUM text format); others are counted in ``counts.outside_poses``.
    """

    def __init__(
        self,
        bag: str | Path,
        reference: ReferencePoses,
        config: LoopmapConfig,
        topic: str | None = None,
        max_pose_gap_s: float = 1.0,
        end_tolerance_s: float = 1e-3,
    ) -> None:
        from slam.io import open_source

        self.reference = reference
        self.config = config
        self.source = open_source(bag, topic=topic or config.input.topic)
        self.max_pose_gap_ns = int(max_pose_gap_s * 1e9)
        self.end_tolerance_ns = int(end_tolerance_s * 1e9)
        self.counts = SamplingCounts()

    def __len__(self) -> int:
        """Scans in the bag (not places: those are known only after a pass)."""
        return len(self.source)

    def _pose_at(self, stamp_ns: int) -> np.ndarray | None:
        from slam.geometry import interpolate_poses

        stamps = self.reference.stamps_ns
        if stamp_ns < stamps[0] - self.end_tolerance_ns or stamp_ns > stamps[-1] + self.end_tolerance_ns:
            return None
        right = int(np.searchsorted(stamps, stamp_ns))
        if 0 < right < len(stamps) and stamps[right] - stamps[right - 1] > self.max_pose_gap_ns:
            nearest = min(stamp_ns - stamps[right - 1], stamps[right] - stamp_ns)
            if nearest > self.end_tolerance_ns:
                return None
        # Only the two poses around the stamp take part (clamped at the ends).
        around = slice(max(right - 1, 0), min(right + 1, len(stamps)))
        origin = stamps[around][0]
        return interpolate_poses(
            (stamps[around] - origin) * 1e-9, self.reference.poses[around], np.array([(stamp_ns - origin) * 1e-9])
        )[0]

    def __iter__(self) -> Iterator[PlaceSample]:
        return self.samples()

    def samples(self, advance: Callable[[], None] | None = None) -> Iterator[PlaceSample]:
        """The places in stamp order; ``advance`` is called once per scan read (progress bars)."""
        from slam.keyframes import KeyframeTracker
        from slam.odometry import SweepPreparer

        self.counts = counts = SamplingCounts()
        sweeps = SweepPreparer(self.config.odometry)
        tracker = KeyframeTracker(self.config.keyframes, self.config.mapping.voxel_size)
        for scan in self.source:
            if advance is not None:
                advance()
            counts.scans += 1
            if len(scan.points) < self.config.input.min_points:
                counts.too_few_points += 1
                continue
            pose = self._pose_at(scan.stamp_ns)
            if pose is None:
                counts.outside_poses += 1
                if counts.used == 0 and scan.stamp_ns > self.reference.stamps_ns[-1]:
                    break  # stamps only grow: nothing later can overlap either
                continue
            counts.used += 1
            sweep = sweeps.prepare(scan)
            sweeps.record(scan.stamp_ns, pose)
            keyframe = tracker.add_sweep(scan.index, scan.stamp_ns, pose, sweep)
            if keyframe is not None:
                counts.keyframes += 1
                yield PlaceSample(keyframe.id, keyframe.stamp_ns, keyframe.pose, keyframe.travel, keyframe.place)
        counts.warnings = list(self.source.info.warnings)
        if counts.used == 0:
            first, last = self.reference.span_s
            raise InputError(
                f"no scan of {self.source.info.path} lies within the poses of {self.reference.path} "
                f"({first:.3f} s to {last:.3f} s): do the bag and the pose file belong together?"
            )
