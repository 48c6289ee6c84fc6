"""Odometry backends behind one interface: a scan in, its pose and deskewed points out."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from slam.config import OdometryConfig
from slam.geometry import MotionModel, crop_range, deskew
from slam.types import Scan


@dataclass
class OdometryStep:
    """What odometry made of one scan: its pose and the points it used, deskewed to the stamp."""

    pose: np.ndarray
    points: np.ndarray
    intensity: np.ndarray | None
    information: np.ndarray | None = None  # 6x6 registration Hessian (rotation, translation)


class SweepPreparer:
    """What every backend does before registering: crop to the odometry's range and deskew
    the sweep to its header stamp with the recent average velocity (see ``MotionModel``)."""

    def __init__(self, config: OdometryConfig) -> None:
        self.config = config
        self.motion = MotionModel()
        self._last_stamp_ns: int | None = None
        self._period = 0.0

    def prepare(self, scan: Scan) -> tuple[np.ndarray, np.ndarray | None]:
        """(points, intensity) of the scan, cropped and deskewed."""
        points, intensity, times = crop_range(
            scan.points, self.config.max_range, scan.intensity, scan.time, min_range=self.config.min_range
        )
        if self._last_stamp_ns is not None:
            self._period = (scan.stamp_ns - self._last_stamp_ns) * 1e-9
        self._last_stamp_ns = scan.stamp_ns
        motion = self.motion.delta(self._period)
        if self.config.deskew and times is not None and motion is not None:
            points = deskew(points, times, motion, self._period)
        return points, intensity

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
