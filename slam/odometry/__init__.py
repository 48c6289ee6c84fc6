"""Odometry backends behind one interface: a scan in, its pose and deskewed points out."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from slam.geometry import MotionModel, crop_range, deskew, scaled_motion, voxel_centroids, voxel_downsample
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
        self._sample: tuple[float, np.ndarray, np.ndarray | None] | None = None  # see keep_sample

    def _deskew(self, points: np.ndarray, times: np.ndarray | None) -> np.ndarray:
        if times is None:
            return points
        return deskew(points, times, self._motion, self._period)

    def __getstate__(self) -> dict:
        # Sent to another process (``slam.odometry_process``): the raw points only when they
        # are still to be deskewed, and as float32 when that loses nothing (drivers write
        # float32 coordinates): half the bytes through the pipe.
        state = dict(self.__dict__)
        if self._deskewed is not None:
            state["raw_points"] = state["_times"] = None
        elif self.raw_points is not None:
            single = self.raw_points.astype(np.float32)
            if np.array_equal(single, self.raw_points):
                state["raw_points"] = single
        return state

    def __setstate__(self, state: dict) -> None:
        if state["raw_points"] is not None:
            state["raw_points"] = state["raw_points"].astype(np.float64)
        self.__dict__.update(state)

    def keep_sample(self, voxel_size: float) -> None:
        """Compute ``deskewed_sample(voxel_size)`` now and keep only that: all the keyframes
        take of a sweep. The odometry process does this for the build process when that
        falls behind (``slam.odometry_process``); the points are the same either way."""
        self._sample = (voxel_size, *self.deskewed_sample(voxel_size))
        self.raw_points = self.intensity = self._times = self._deskewed = None

    def deskew_all(self) -> np.ndarray:
        """(N,3) every point, deskewed (computed once, on the first call or use of ``points``)."""
        if self.raw_points is None and self._deskewed is None:
            raise RuntimeError(f"this sweep keeps its {self._sample[0]} m sample only (keep_sample)")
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
        if self._sample is not None:
            kept_voxel, points, intensity = self._sample
            if voxel_size != kept_voxel:
                raise RuntimeError(f"this sweep keeps its {kept_voxel} m sample only, not {voxel_size} m")
            return points, intensity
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


class IntervalRegistration:
    """The scans in order in, each with its odometry step out, in the same order.

    Registering to the local map is most of the odometry's cost, and on a vehicle moving
    smoothly it can run at a fraction of the scan rate (as LOAM maps at 1 Hz from 10 Hz
    scans). With ``every`` > 1 a scan is left unregistered when the one before registered from
    the constant-velocity guess, and at most ``every`` - 1 in a row: it waits for the next
    registered scan and gets the pose between the two at its stamp, its sweep deskewed with
    the same recent motion as a registered one, and no registration Hessian. ``every`` = 1
    registers every scan (any backend); more needs one with ``leave_out``, ``register_sweep`` and ``smooth``
    (the GICP backend). A scan with fewer than ``min_points`` points gets no step (None).
    """

    def __init__(self, odometry: Odometry, every: int, min_points: int) -> None:
        self.odometry = odometry
        self.every = every
        if every > 1:
            # The deskewing velocity is averaged over the same time as when every scan is
            # registered (fewer registered scans): over four scans' poses it lagged in turns,
            # and the orchard's odometry ATE rose 0.0169 -> 0.0214 m instead of 0.0177 m.
            motion = odometry.sweeps.motion
            motion.window = max(2, round(motion.window / every))
        self.min_points = min_points
        self._last: tuple[int, np.ndarray] | None = None  # stamp and pose of the last registered scan
        self._waiting: list[tuple[Scan, Sweep | None]] = []  # sweep None: too few points

    def add(self, scan: Scan) -> list[tuple[Scan, OdometryStep | None]]:
        """The scans whose steps are known now: this one, or none (it waits), or those that
        waited for it and then it."""
        if len(scan.points) < self.min_points:
            if self._waiting:
                self._waiting.append((scan, None))
                return []
            return [(scan, None)]
        if self.every == 1:
            return [(scan, self.odometry.register(scan))]
        left_out = sum(sweep is not None for _, sweep in self._waiting)
        if self._last is not None and left_out < self.every - 1 and self.odometry.smooth:
            self._waiting.append((scan, self.odometry.leave_out(scan)))
            return []
        return self._register(scan, self.odometry.sweeps.prepare(scan))

    def finish(self) -> list[tuple[Scan, OdometryStep | None]]:
        """The scans still waiting at the end: the newest with points is registered."""
        registrable = [i for i, (_, sweep) in enumerate(self._waiting) if sweep is not None]
        if not registrable:
            waiting, self._waiting = self._waiting, []
            return [(scan, None) for scan, _ in waiting]
        newest = registrable[-1]
        scan, sweep = self._waiting[newest]
        after = self._waiting[newest + 1:]
        self._waiting = self._waiting[:newest]
        return self._register(scan, sweep) + [(late, None) for late, _ in after]

    def _register(self, scan: Scan, sweep: Sweep) -> list[tuple[Scan, OdometryStep | None]]:
        step = self.odometry.register_sweep(scan.stamp_ns, sweep)
        ready: list[tuple[Scan, OdometryStep | None]] = []
        if self._waiting:
            start_ns, start_pose = self._last
            motion = np.linalg.inv(start_pose) @ step.pose
            span = scan.stamp_ns - start_ns
            for waiting, waiting_sweep in self._waiting:
                if waiting_sweep is None:
                    ready.append((waiting, None))
                    continue
                pose = start_pose @ scaled_motion(motion, (waiting.stamp_ns - start_ns) / span)
                ready.append((waiting, OdometryStep(pose=pose, sweep=waiting_sweep)))
        ready.append((scan, step))
        self._last = (scan.stamp_ns, step.pose)
        self._waiting = []
        return ready
