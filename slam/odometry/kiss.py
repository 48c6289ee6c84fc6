"""KISS-ICP odometry, configured from loopmap's config.

loopmap deskews itself (constant velocity, to the header stamp) and hands KISS-ICP the
deskewed points: KISS-ICP normalises per-point times by their own min/max, which places the
pose at a time other than the header stamp and stretches partial sweeps. Poses here are at
the header stamp, so trajectories compare with ground truth and reference poses directly.
"""

from __future__ import annotations

import numpy as np

from slam.config import OdometryConfig
from slam.odometry import OdometryStep, SweepPreparer
from slam.types import Scan


def kiss_config(config: OdometryConfig):
    """Translate loopmap's odometry section into a ``KISSConfig``."""
    from kiss_icp.config.parser import KISSConfig

    kiss = KISSConfig()
    kiss.data.max_range = config.max_range
    kiss.data.min_range = config.min_range
    kiss.data.deskew = False
    kiss.mapping.voxel_size = config.voxel_size
    kiss.mapping.max_points_per_voxel = config.max_points_per_voxel
    kiss.adaptive_threshold.initial_threshold = config.initial_threshold
    kiss.adaptive_threshold.min_motion_th = config.min_motion_threshold
    kiss.registration.max_num_iterations = config.max_iterations
    kiss.registration.convergence_criterion = config.convergence_criterion
    kiss.registration.max_num_threads = config.max_threads
    return kiss


class KissOdometry:
    def __init__(self, config: OdometryConfig) -> None:
        from kiss_icp.kiss_icp import KissICP

        self.config = config
        self.kiss = KissICP(kiss_config(config))
        self.sweeps = SweepPreparer(config)

    def register(self, scan: Scan) -> OdometryStep:
        sweep = self.sweeps.prepare(scan)
        self.kiss.register_frame(sweep.points, np.empty(0))
        self.sweeps.record(scan.stamp_ns, self.kiss.last_pose)
        return OdometryStep(pose=self.kiss.last_pose.copy(), sweep=sweep)
