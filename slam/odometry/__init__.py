"""Odometry backends behind one interface: a scan in, its pose and deskewed points out."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from slam.geometry import MotionModel, crop_range, deskew, voxel_centroids, voxel_downsample
from slam.types import Scan

if TYPE_CHECKING:  # annotations only: `map build` spawns the odometry process before pydantic is imported
    from slam.config import OdometryConfig


class Sweep:
    """A scan cropped to the odometry's range, with the motion that deskews it to its header
    stamp. Points are deskewed where and as far as they are used: registration deskews the
    voxel means it uses (``deskewed_centroids``), the keyframes one point per map voxel
    (``deskewed_sample``); ``points`` deskews every point (once)."""

    def __init__(
        self, points: np.ndarray, intensity: np.ndarray | None, times: np.ndarray | None,
        motion: np.ndarray | None, period: float,
    ) -> None:
        self.raw_points = points
        self.intensity = intensity
        self._times = times  # None: nothing to deskew
        self._motion = motion
        self._period = period
        self._deskewed: np.ndarray | None = None

    def _deskew(self, points: np.ndarray, times: np.ndarray | None) -> np.ndarray:
        if times is None:
            return points
        return deskew(points, times, self._motion, self._period)

    def __getstate__(self) -> dict:
        # Sent to another process (``slam.odometry.process``): the raw points only when they
        # are still to be deskewed, and as float32 when that loses nothing (drivers write
        # float32 coordinates): half the bytes through the pipe.
        state = dict(self.__dict__)
        if self._deskewed is not None:
            state["raw_points"] = state["_times"] = None
        else:
            single = self.raw_points.astype(np.float32)
            if np.array_equal(single, self.raw_points):
                state["raw_points"] = single
        return state

    def __setstate__(self, state: dict) -> None:
        if state["raw_points"] is not None:
            state["raw_points"] = state["raw_points"].astype(np.float64)
        self.__dict__.update(state)

    def deskew_all(self) -> np.ndarray:
        """(N,3) every point, deskewed (computed once, on the first call or use of ``points``)."""
        if self._deskewed is None:
            self._deskewed = self._deskew(self.raw_points, self._times)
        return self._deskewed

    @property
    def points(self) -> np.ndarray:
        return self.deskew_all()

    def deskewed_sample(self, voxel_size: float) -> tuple[np.ndarray, np.ndarray | None]:
        """(M,3) the first point of each ``voxel_size`` voxel of the raw points, deskewed, and
        its intensity: the scan at that resolution for a fraction of deskewing every point
        (a voxel's points are a few centimetres of sweep apart, so its grid is that of the
        deskewed points but for those)."""
        if self._deskewed is not None or self._times is None:
            return voxel_downsample(self.points, voxel_size, self.intensity)
        points, intensity, times = voxel_downsample(self.raw_points, voxel_size, self.intensity, self._times)
        return self._deskew(points, times), intensity

    def deskewed_centroids(self, voxel_size: float) -> np.ndarray:
        """(M,3) the deskewed mean point of each ``voxel_size`` voxel (voxels of the raw
        points; a voxel's few centimetres of sweep deskew as their mean time does)."""
        if self._deskewed is not None or self._times is None:
            return voxel_centroids(self.points, voxel_size)[0]
        points, times = voxel_centroids(self.raw_points, voxel_size, self._times)
        return self._deskew(points, times)


@dataclass
class OdometryStep:
    """What odometry made of one scan: its pose and its sweep (deskewed to the stamp)."""

    pose: np.ndarray
    sweep: Sweep
    information: np.ndarray | None = None  # 6x6 registration Hessian (rotation, translation)

    @property
    def points(self) -> np.ndarray:
        return self.sweep.points

    @property
    def intensity(self) -> np.ndarray | None:
        return self.sweep.intensity


class SweepPreparer:
    """What every backend does before registering: crop to the odometry's range and attach
    the deskewing motion (the recent average velocity, see ``MotionModel``)."""

    def __init__(self, config: OdometryConfig) -> None:
        self.config = config
        self.motion = MotionModel()
        self._last_stamp_ns: int | None = None
        self._period = 0.0

    def prepare(self, scan: Scan) -> Sweep:
        """The scan's sweep: cropped, with the deskewing motion when its points carry times."""
        points, intensity, times = crop_range(
            scan.points, self.config.max_range, scan.intensity, scan.time, min_range=self.config.min_range
        )
        if self._last_stamp_ns is not None:
            self._period = (scan.stamp_ns - self._last_stamp_ns) * 1e-9
        self._last_stamp_ns = scan.stamp_ns
        motion = self.motion.delta(self._period) if self.config.deskew and times is not None else None
        if motion is None or self._period <= 0:
            return Sweep(points, intensity, None, None, 0.0)
        return Sweep(points, intensity, times, motion, self._period)

    def record(self, stamp_ns: int, pose: np.ndarray) -> None:
        """The pose registration found for the scan just prepared."""
        self.motion.update(stamp_ns, pose)


class Odometry(Protocol):
    def register(self, scan: Scan) -> OdometryStep: ...


def make_odometry(config: OdometryConfig) -> Odometry:
    """The backend the config names (``odometry.backend``)."""
    if config.backend == "kiss-icp":
        from slam.odometry.kiss import KissOdometry

        return KissOdometry(config)
    if config.backend == "gicp":
        from slam.odometry.gicp import GicpOdometry

        return GicpOdometry(config)
    raise ValueError(f"unknown odometry backend {config.backend!r}")
