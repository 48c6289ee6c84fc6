"""Odometry: backends behind one protocol (``Odometry``), and the stream every command runs
(``make_odometry``): scans in order in, each with its pose and deskewed sweep out."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from slam.geometry import (
    MotionModel, crop_range, deskew, rotation_angle, scaled_motion, voxel_centroids, voxel_downsample,
)
from slam.types import Scan

if TYPE_CHECKING:
    from slam.config import LoopmapConfig, OdometryConfig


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

    @property
    def motion(self) -> np.ndarray | None:
        """The motion over ``period`` that deskews the sweep (None: not deskewed)."""
        return self._motion

    def with_motion(self, motion: np.ndarray) -> Sweep:
        """The same sweep deskewed with another motion over the same period."""
        return Sweep(self.raw_points, self.intensity, self._times, motion, self._period)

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
    # The registration's own measure of fit: the share of the scan's points it matched to the
    # local map (None where the backend does not report it: KISS-ICP, left-out scans).
    inlier_share: float | None = None
    # How far registration moved the constant-velocity prediction, the second estimate of
    # every scan: ``guess_deviation`` (m; None for left-out scans and the first scan).
    guess_deviation: float | None = None

    @property
    def points(self) -> np.ndarray:
        return self.sweep.points

    @property
    def intensity(self) -> np.ndarray | None:
        return self.sweep.intensity


def guess_deviation(guess: np.ndarray, pose: np.ndarray, max_range: float) -> float:
    """How far ``pose`` moves a point at ``max_range`` from where the prediction ``guess``
    puts it, at most (KISS-ICP's measure of its constant-velocity prediction's error, which
    its adaptive threshold is the spread of): the disagreement of the two estimates a scan
    has, the one before registration and the one after."""
    deviation = np.linalg.inv(guess) @ pose
    return float(2.0 * max_range * np.sin(rotation_angle(deviation) / 2.0) + np.linalg.norm(deviation[:3, 3]))


class SweepPreparer:
    """What every backend does before registering: crop to the odometry's range and attach
    the deskewing motion (the recent average velocity, see ``MotionModel``)."""

    def __init__(self, config: OdometryConfig) -> None:
        self.config = config
        # The velocity is averaged over the same time whatever share of the scans registers:
        # over four registered scans' poses when every second one is left out, it lagged in
        # turns (the orchard's odometry ATE rose 0.0169 -> 0.0214 m instead of 0.0177 m).
        self.motion = MotionModel(window=max(2, round(4 / config.register_every)))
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
    """A backend: each scan, in order, is either registered to the local map or left out.

    ``register(scan)`` is ``register_sweep(scan.stamp_ns, prepare(scan))``. A left-out scan
    (``leave_out``) has its sweep prepared as for registering, and the next registered scan's
    constant-velocity guess spans it too. ``smooth`` says whether the last registered scan
    agreed with its constant-velocity guess, by the backend's own measure of fit: only then
    may the next scan be left out (``OdometryStream``)."""

    smooth: bool

    def register(self, scan: Scan) -> OdometryStep: ...

    def prepare(self, scan: Scan) -> Sweep: ...

    def register_sweep(self, stamp_ns: int, sweep: Sweep) -> OdometryStep: ...

    def leave_out(self, scan: Scan) -> Sweep: ...


def make_backend(config: OdometryConfig) -> Odometry:
    """The backend the config names (``odometry.backend``), unwrapped: ``make_odometry`` is
    what the commands run."""
    if config.backend == "kiss-icp":
        from slam.odometry.kiss import KissOdometry

        return KissOdometry(config)
    if config.backend == "gicp":
        from slam.odometry.gicp import GicpOdometry

        return GicpOdometry(config)
    raise ValueError(f"unknown odometry backend {config.backend!r}")


def make_odometry(config: LoopmapConfig) -> OdometryStream:
    """The odometry of `map build`, `map relocalize` and `map merge` alike: the configured
    backend, scans with fewer than ``input.min_points`` points skipped, every
    ``odometry.register_every``-th scan registered while the motion is smooth."""
    return OdometryStream(make_backend(config.odometry), config.odometry.register_every, config.input.min_points)


class OdometryStream:
    """The scans in order in (``add``), each with its odometry step out, in the same order;
    ``finish`` at the end gives the scans still waiting.

    Registering to the local map is most of the odometry's cost, and on a vehicle moving
    smoothly it can run at a fraction of the scan rate (as LOAM maps at 1 Hz from 10 Hz
    scans). With ``every`` > 1 a scan is left unregistered when the one before registered
    from the constant-velocity guess (``Odometry.smooth``), and at most ``every`` - 1 in a
    row: it waits for the next registered scan and gets the pose between the two at its
    stamp, its sweep deskewed with the same recent motion as a registered one, and no
    registration Hessian. Whenever the motion is not smooth every scan registers.
    ``every`` = 1 registers every scan. A scan with fewer than ``min_points`` points gets no
    step (None).
    """

    def __init__(self, odometry: Odometry, every: int, min_points: int) -> None:
        self.odometry = odometry
        self.every = every
        self.min_points = min_points
        self._last: tuple[int, np.ndarray] | None = None  # stamp and pose of the last registered scan
        self._waiting: list[tuple[Scan, Sweep | None]] = []  # sweep None: too few points
        self.scans = 0  # scans added
        self.too_few = 0  # scans with fewer than min_points points
        self.first_too_few: int | None = None  # the index of the first of them

    def too_few_points_note(self) -> str | None:
        """The warning a run gives for the scans that got no step, or None when all did."""
        if not self.too_few:
            return None
        return (
            f"{self.too_few} of {self.scans} scans have fewer than input.min_points = "
            f"{self.min_points} valid points (the first is scan {self.first_too_few}): skipped"
        )

    def add(self, scan: Scan) -> list[tuple[Scan, OdometryStep | None]]:
        """The scans whose steps are known now: this one, or none (it waits), or those that
        waited for it and then it."""
        self.scans += 1
        if len(scan.points) < self.min_points:
            self.too_few += 1
            if self.first_too_few is None:
                self.first_too_few = scan.index
            if self._waiting:
                self._waiting.append((scan, None))
                return []
            return [(scan, None)]
        left_out = sum(sweep is not None for _, sweep in self._waiting)
        if self._last is not None and left_out < self.every - 1 and self.odometry.smooth:
            self._waiting.append((scan, self.odometry.leave_out(scan)))
            return []
        return self._register(scan, self.odometry.prepare(scan))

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
