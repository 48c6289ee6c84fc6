"""KISS-ICP odometry, configured from loopmap's config.

loopmap deskews itself (constant velocity, to the header stamp) and hands KISS-ICP the
deskewed points: KISS-ICP normalises per-point times by their own min/max, which places the
pose at a time other than the header stamp and stretches partial sweeps. Poses here are at
the header stamp, so trajectories compare with ground truth and reference poses directly.
"""

from __future__ import annotations

import numpy as np

from slam.config import OdometryConfig
from slam.geometry import scaled_motion
from slam.odometry import OdometryStep, Sweep, SweepPreparer, guess_deviation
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
    # One thread: KISS-ICP sums its linear system with TBB's parallel reduce, whose order (so
    # the pose's last bits) follows the load on several; outputs must not depend on it.
    kiss.registration.max_num_threads = 1
    return kiss


class KissOdometry:
    def __init__(self, config: OdometryConfig) -> None:
        from kiss_icp.kiss_icp import KissICP

        self.config = config
        self.kiss = KissICP(kiss_config(config))
        self.sweeps = SweepPreparer(config)
        # Whether the last registration's correction of the constant-velocity guess was
        # within KISS-ICP's own estimate of its prediction error (the adaptive threshold's
        # sigma), measured as KISS-ICP measures it (``guess_deviation``).
        self.smooth = False
        self._delta = np.eye(4)  # motion between the last two registered scans ...
        self._last_steps = 1  # ... which were this many scans apart
        self._left_out = 0  # scans left unregistered since the last registered one
        self._started = False

    def register(self, scan: Scan) -> OdometryStep:
        return self.register_sweep(scan.stamp_ns, self.prepare(scan))

    def prepare(self, scan: Scan) -> Sweep:
        return self.sweeps.prepare(scan)

    def leave_out(self, scan: Scan) -> Sweep:
        """The scan's sweep, prepared as for registering it, when it is left unregistered
        (OdometryStream): the next guess then spans the scans left out too."""
        self._left_out += 1
        return self.sweeps.prepare(scan)

    def register_sweep(self, stamp_ns: int, sweep: Sweep) -> OdometryStep:
        """Register a sweep ``prepare`` made (``register`` does both)."""
        kiss = self.kiss
        steps = self._left_out + 1
        if steps != self._last_steps:
            # KISS-ICP's guess repeats the last registered motion: scaled to the scans since.
            kiss.last_delta = scaled_motion(self._delta, steps / self._last_steps)
        guess = kiss.last_pose @ kiss.last_delta
        sigma = kiss.adaptive_threshold.get_threshold()
        kiss.register_frame(sweep.points, np.empty(0))
        error = guess_deviation(guess, kiss.last_pose, self.config.max_range)
        started, self._started = self._started, True
        self.smooth = started and error <= sigma
        self._delta, self._last_steps, self._left_out = kiss.last_delta, steps, 0
        self.sweeps.record(stamp_ns, kiss.last_pose)
        return OdometryStep(pose=kiss.last_pose.copy(), sweep=sweep, guess_deviation=error if started else None)

