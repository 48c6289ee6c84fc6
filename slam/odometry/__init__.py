"""Odometry backends behind one interface: a scan in, its pose and deskewed points out."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from slam.config import OdometryConfig
from slam.types import Scan


@dataclass
class OdometryStep:
    """What odometry made of one scan: its pose and the points it used, deskewed to the stamp."""

    pose: np.ndarray
    points: np.ndarray
    intensity: np.ndarray | None
    information: np.ndarray | None = None  # 6x6 registration Hessian (rotation, translation)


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
