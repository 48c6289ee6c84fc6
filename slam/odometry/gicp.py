"""GICP odometry against a local Gaussian voxel map (small_gicp).

Each deskewed scan is registered to a sliding voxel map of the recent scans (least recently
seen voxels are dropped): a point to the voxel it falls in (VGICP), or to the nearest voxel
mean with covariances that keep each neighbourhood's shape (``gicp.correspondences: nearest``,
``shape_gicp``). The initial guess is the constant-velocity
prediction *and* the no-motion one; when neither explains the scan well (hand-held sensors
swinging 20-30 degrees between 2 Hz sweeps, sharp turns), yaw-offset hypotheses are tried too
and the one with the most inliers wins. "Well" is relative to the inlier share of the
last scans, since open or narrow-FOV scenes never reach a fixed one. The registration Hessian is kept per scan: it tells
which directions the scene constrains (the corridor problem) and feeds the pose graph.
"""

from __future__ import annotations

import statistics
from collections import deque
from dataclasses import dataclass

import numpy as np

from slam.config import OdometryConfig
from slam.geometry import scaled_motion, yaw_rotation
from slam.odometry import OdometryStep, Sweep, SweepPreparer, guess_deviation
from slam.odometry.shape_gicp import NearestMeanTarget, cloud_covariances
from slam.odometry.shape_gicp import align as shape_gicp_align
from slam.types import Scan


@dataclass
class SourceScan:
    """A sweep's voxel means as small_gicp's cloud (for VGICP and the local map) and as an
    array with the shape covariances of nearest-mean correspondences (None for VGICP)."""

    cloud: object
    points: np.ndarray
    covariances: np.ndarray | None

    def size(self) -> int:
        return len(self.points)


def _inlier_share(result, source: SourceScan) -> float:
    """The share of ``source``'s points the registration ``result`` matched to the map."""
    return result.num_inliers / max(source.size(), 1)


class GicpOdometry:
    def __init__(self, config: OdometryConfig) -> None:
        import small_gicp

        self._small_gicp = small_gicp
        self.config = config
        gicp = config.gicp
        self.local_map = small_gicp.GaussianVoxelMap(gicp.map_voxel_size)
        self.local_map.set_lru(horizon=gicp.map_horizon, clear_cycle=10)
        self.threads = config.max_threads
        self.pose = np.eye(4)
        self.delta = np.eye(4)  # motion between the last two registered scans ...
        self._last_steps = 1  # ... which were this many scans apart
        self._left_out = 0  # scans left unregistered since the last registered one
        self._started = False
        self.sweeps = SweepPreparer(config)
        # Whether the last scan registered from the constant-velocity guess: the motion is
        # smooth enough to interpolate over a scan left unregistered (OdometryStream).
        self.smooth = False
        self.hypotheses_tried = 0
        # Inlier shares of the last scans: what "explains the scan well" means in this scene.
        self._recent_inliers: deque[float] = deque(maxlen=20)
        self._end_pose: np.ndarray | None = None  # pose at the end of the last registered sweep
        self._target = None  # the nearest-neighbour target of the map as it is (None: not made yet)

    def _source(self, sweep) -> SourceScan:
        """The registration's source: the deskewed voxel means, with the covariances the
        correspondences use (small_gicp's for VGICP, ``shape_gicp``'s for nearest means)."""
        sg = self._small_gicp
        points = np.ascontiguousarray(sweep.deskewed_centroids(self.config.voxel_size), dtype=np.float64)
        cloud = sg.PointCloud(points)
        if len(points) == 0:
            return SourceScan(cloud, points, None)
        if self.config.gicp.correspondences == "nearest":
            # small_gicp's covariances of this cloud stay unset: with nearest means only the
            # local map's voxel means are read, never the voxel covariances they would sum into.
            return SourceScan(cloud, points, cloud_covariances(points))
        sg.estimate_covariances(cloud, sg.KdTree(cloud, num_threads=self.threads), num_neighbors=10,
                                num_threads=self.threads)
        return SourceScan(cloud, points, None)

    def _nearest_target(self) -> NearestMeanTarget:
        """The local map's voxel means as the target of nearest-mean correspondences, made
        once per map state.

        Matched to the voxel it falls in, a point's Gaussian changes where it crosses a voxel
        face, so the cost steps along the directions the scene constrains weakly (along an
        orchard row, where trunks and posts a few voxels wide hold the position): the fit
        jitters scan to scan by a good part of a voxel. A nearest mean changes half-way
        between two means, where both are about as near, so the cost is nearly continuous."""
        if self._target is None:
            self._target = NearestMeanTarget(np.asarray(self.local_map.voxel_points())[:, :3])
        return self._target

    def _align(self, source, initial: np.ndarray, max_iterations: int | None = None):
        # VGICP on one thread: small_gicp sums the Hessian per thread over dynamically
        # scheduled chunks, so on several threads the sums' order, hence the pose's last bits,
        # change with the load and the thread count, and outputs are not reproducible. Its
        # KD-tree and covariances are per point and use ``threads`` with identical results.
        # shape_gicp (nearest means) runs on one thread throughout.
        result = None
        transform = initial
        iterations = max_iterations or self.config.gicp.max_iterations
        for distance in self.config.gicp.correspondence_schedule:
            if self.config.gicp.correspondences == "nearest":
                result = shape_gicp_align(
                    self._nearest_target(), source.points, source.covariances, transform, distance, iterations
                )
            else:
                result = self._small_gicp.align(
                    self.local_map, source.cloud, transform,
                    max_correspondence_distance=distance, num_threads=1, max_iterations=iterations,
                )
            transform = result.T_target_source
        return result

    def _best_of(self, source, initials: list[np.ndarray]):
        """(inlier share, result) of the initial guess that registers best. Several guesses
        are compared after a few iterations each and only the best is registered in full:
        the ones that fail would otherwise run to the iteration limit."""
        if len(initials) > 1:
            screened = [self._align(source, initial, self.config.gicp.screening_iterations) for initial in initials]
            initials = [max(screened, key=lambda result: _inlier_share(result, source)).T_target_source]
        result = self._align(source, initials[0])
        return _inlier_share(result, source), result

    def _distances_to_map(self, source: SourceScan, result) -> np.ndarray:
        """(N,) the squared distance of each registered source point to its nearest map mean,
        capped at the correspondence gate (a point with nothing near counts as at the gate).
        Unlike the registration's own cost it does not depend on the covariances, which
        change with the deskewing it is used to judge."""
        gate = self.config.gicp.correspondence_schedule[-1]
        transform = result.T_target_source
        moved = source.points @ transform[:3, :3].T + transform[:3, 3]
        _, squared = self._nearest_target().nearest(moved)
        return np.minimum(squared, gate**2)

    def _deskewed_from_continuity(
        self, sweep: Sweep, source: SourceScan, best: tuple[float, object],
    ) -> tuple[Sweep, SourceScan, tuple[float, object]]:
        """The sweep deskewed again, with a motion estimated from the scan itself, its source
        and its registration, if the sweep then lies closer to the map than ``best``'s (else
        the three as they came).

        A sweep starts where the last one ended (``_end_pose``): that is a second estimate
        of the pose at this stamp, besides the registration's. The motion that deskewed the
        sweep is the recent average velocity, which lags whenever the motion changes (a
        hand-held sensor's sway, a turn): registered, a sweep deskewed with a wrong motion
        lands between its stamp and its middle, and the two estimates disagree by about half
        the motion's error. The motion is corrected by that disagreement (once: iterating
        it couples consecutive sweeps through ``_end_pose`` and does not converge), the sweep
        is deskewed with it and registered from the first result. A disagreement does not say
        which estimate is wrong (a registration error looks the same), so the map decides:
        a sweep deskewed with the right motion is sharper, and lies closer to the map
        (``_distances_to_map``), than one deskewed with a wrong motion."""
        if sweep.motion is None or self._end_pose is None or self._left_out:
            return sweep, source, best
        correction = np.linalg.inv(self._end_pose) @ best[1].T_target_source
        refined_sweep = sweep.with_motion(correction @ sweep.motion)
        refined_source = self._source(refined_sweep)  # the same raw voxels: as many points as ``source``
        refined = self._align(refined_source, best[1].T_target_source)
        # Closer on average decides. Asking for more than two standard errors of the mean
        # difference (both sources are the means of the same raw voxels, so it pairs point by
        # point) lost more bags on the corpus, not fewer: where the map misjudges, it does so
        # by far (docs/odometry.md).
        if self._distances_to_map(refined_source, refined).mean() < self._distances_to_map(source, best[1]).mean():
            return refined_sweep, refined_source, (_inlier_share(refined, refined_source), refined)
        return sweep, source, best

    def register(self, scan: Scan) -> OdometryStep:
        return self.register_sweep(scan.stamp_ns, self.prepare(scan))

    def prepare(self, scan: Scan) -> Sweep:
        return self.sweeps.prepare(scan)

    def leave_out(self, scan: Scan) -> Sweep:
        """The scan's sweep, prepared as for registering it, when it is left unregistered
        (OdometryStream): the next guess then spans the scans left out too."""
        self._left_out += 1
        return self.sweeps.prepare(scan)

    def _constant_velocity_guess(self) -> np.ndarray:
        # The last motion per scan interval, over the intervals since the last registered
        # scan. Counted in scans, not seconds: bags of keyframes (hku_mb) have uneven stamps
        # but even travel between them.
        steps = self._left_out + 1
        if steps == self._last_steps:
            return self.pose @ self.delta
        return self.pose @ scaled_motion(self.delta, steps / self._last_steps)

    def register_sweep(self, stamp_ns: int, sweep: Sweep) -> OdometryStep:
        """Register a sweep ``prepare`` made (``register`` does both)."""
        cfg = self.config
        source = self._source(sweep)
        information = inlier_share = deviation = None
        self.smooth = False
        if self._started and source.size() > 0:
            # statistics, not numpy: twenty numbers, every registered scan (numpy's per-call
            # overhead is larger than the work).
            typical = statistics.median(self._recent_inliers) if self._recent_inliers else 1.0
            good_enough = cfg.gicp.hypothesis_inlier_ratio * typical
            # Cheapest first: constant velocity; then standing still; then turned in yaw.
            guess = self._constant_velocity_guess()
            best = self._best_of(source, [guess])
            self.smooth = best[0] >= good_enough
            if best[0] < good_enough:
                best = max(best, self._best_of(source, [self.pose]), key=lambda item: item[0])
            if best[0] < good_enough:
                self.hypotheses_tried += 1
                wider = [self.pose @ yaw_rotation(np.radians(a)) for a in cfg.gicp.yaw_hypotheses_deg]
                best = max(best, self._best_of(source, wider), key=lambda item: item[0])
            if cfg.gicp.deskew_from_continuity:
                sweep, source, best = self._deskewed_from_continuity(sweep, source, best)
            self._recent_inliers.append(best[0])
            new_pose = best[1].T_target_source
            information = np.asarray(best[1].H)
            inlier_share = best[0]
            deviation = guess_deviation(guess, new_pose, cfg.max_range)
            self.delta = np.linalg.inv(self.pose) @ new_pose
            self._last_steps = self._left_out + 1
            self.pose = new_pose
        # Where this sweep ends: the next one starts there (the motion spans the stamp interval).
        self._end_pose = self.pose @ sweep.motion if sweep.motion is not None and not self._left_out else None
        self._started = True
        self._left_out = 0
        self.local_map.insert(source.cloud, self.pose)
        self._target = None
        self.sweeps.record(stamp_ns, self.pose)
        return OdometryStep(
            pose=self.pose.copy(), sweep=sweep, information=information, inlier_share=inlier_share,
            guess_deviation=deviation,
        )
