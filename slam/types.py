"""The small shared types every stage speaks.

Conventions, stated once for the whole project:

* points are ``(N, 3) float64`` arrays in metres, in the frame the variable's name says
  (a ``Scan`` holds them in the sensor frame at the header stamp);
* a pose is a ``(4, 4) float64`` homogeneous transform *sensor -> map* (it maps points of
  the sensor frame into the map frame); the map frame is the sensor frame of the first scan,
  as in KISS-ICP's odometry frame;
* a trajectory is a pair ``(stamps_ns (K,) int64, poses (K, 4, 4) float64)``;
* stamps are integer nanoseconds (ROS header stamps); per-point times are float64 seconds
  relative to the header stamp.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Scan:
    """One LiDAR sweep as a reader delivers it; nothing else in loopmap decodes bags."""

    index: int
    stamp_ns: int
    points: np.ndarray
    intensity: np.ndarray | None = None
    ring: np.ndarray | None = None
    time: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        n = len(self.points)
        for name in ("intensity", "ring", "time"):
            values = getattr(self, name)
            if values is not None and len(values) != n:
                raise ValueError(f"Scan.{name} has {len(values)} values for {n} points")

    @property
    def stamp(self) -> float:
        """Header stamp in seconds."""
        return self.stamp_ns * 1e-9


@dataclass
class Place:
    """A keyframe's local cloud: scans accumulated around it, expressed in its own frame."""

    keyframe_id: int
    stamp_ns: int
    points: np.ndarray
    intensity: np.ndarray | None = None
    scan_indices: list[int] = field(default_factory=list)

    def thinned(self, voxel_size: float) -> "Place":
        """The same place with one point per ``voxel_size`` voxel, stored as float32: what a
        build keeps of each place once it is described (ICP verification and map.db read it
        back as float64; a few micrometres of rounding are far below their voxels), half the
        memory of the longest builds' largest holding after the map segments."""
        from slam.geometry import voxel_downsample

        points, intensity = voxel_downsample(self.points, voxel_size, self.intensity)
        return Place(
            self.keyframe_id, self.stamp_ns, points.astype(np.float32),
            None if intensity is None else intensity.astype(np.float32), list(self.scan_indices),
        )


@dataclass
class SourceInfo:
    """What a reader found in the input: shown in summaries and reports."""

    path: str
    kind: str
    topic: str | None = None
    fields: list[str] = field(default_factory=list)
    message_count: int | None = None
    warnings: list[str] = field(default_factory=list)
