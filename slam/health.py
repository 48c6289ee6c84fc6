"""Self-diagnosis of a build: where the odometry is doubtful, and loops the optimized graph
still disagrees with.

A map that may be wrong must say where and why. Two checks, each from the build's own
estimates rather than from tuned world constants:

- **odometry**: per scan, the speed and the jump in velocity against the bag's own motion
  (a robust z-score of the acceleration, never below what a ground vehicle or a walker can
  do), and the registration's degeneracy where the backend measured it. Flagged scans close
  together form the spans reported as "odometry unreliable between scans i and j".
- **graph**: after optimization every accepted loop's residual, as a squared Mahalanobis
  distance in its own measurement information, against the chi-square quantile of 6 degrees
  of freedom; and the robust optimizer's weight (GNC: near 0 = overruled). Loops that the
  corrected map still contradicts mean the correction itself is in doubt.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from slam.geometry import rotation_vector

# What a ground vehicle braking hard or a walker swinging a sensor reaches; a jump in
# velocity beyond both this and the bag's own spread is not motion but a registration error.
PLAUSIBLE_ACCELERATION = 9.81  # m/s^2
PLAUSIBLE_ANGULAR_ACCELERATION = 2 * np.pi  # rad/s^2
# 99 % of the chi-square distribution with 6 degrees of freedom.
CHI2_6DOF_99 = 16.81


@dataclass
class UnreliableSpan:
    first_scan: int
    last_scan: int
    reasons: list[str]

    def describe(self) -> str:
        return f"odometry unreliable between scans {self.first_scan} and {self.last_scan} ({', '.join(self.reasons)})"


@dataclass
class OdometryHealth:
    speed: np.ndarray  # (N,) m/s, per scan (0 for the first)
    acceleration: np.ndarray  # (N,) m/s^2, the jump in velocity at each scan
    angular_acceleration: np.ndarray  # (N,) rad/s^2
    velocity_jump: np.ndarray  # (N,) bool
    degenerate: np.ndarray  # (N,) bool (False where not measured)
    acceleration_limit: float
    angular_acceleration_limit: float
    spans: list[UnreliableSpan] = field(default_factory=list)

    def summary(self) -> dict:
        return {
            "velocity_jumps": int(self.velocity_jump.sum()),
            "degenerate_scans": int(self.degenerate.sum()),
            "max_speed_mps": round(float(self.speed.max()), 3) if len(self.speed) else 0.0,
            "acceleration_limit_mps2": round(self.acceleration_limit, 3),
            "angular_acceleration_limit_radps2": round(self.angular_acceleration_limit, 3),
            "unreliable": [
                {"first_scan": s.first_scan, "last_scan": s.last_scan, "reasons": s.reasons} for s in self.spans
            ],
        }


def _robust_limit(values: np.ndarray, floor: float) -> float:
    """median + 8 scaled MADs of ``values``, at least ``floor``: far outside the bag's own
    motion and beyond what the platform can do."""
    if len(values) == 0:
        return floor
    median = float(np.median(values))
    mad = 1.4826 * float(np.median(np.abs(values - median)))
    return max(floor, median + 8.0 * mad)


def assess_odometry(
    scan_indices: Sequence[int], stamps_ns: Sequence[int], poses: np.ndarray,
    degenerate: Sequence[bool] | None = None, gap_scans: int = 10,
) -> OdometryHealth:
    """The odometry's health per scan; flagged scans within ``gap_scans`` of each other (and
    degenerate runs) are merged into spans, each named by the input's scan indices."""
    poses = np.asarray(poses)
    n = len(poses)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    speed = np.zeros(n)
    acceleration = np.zeros(n)
    angular = np.zeros(n)
    if n >= 2:
        dt = np.maximum(np.diff(stamps) * 1e-9, 1e-6)
        relative = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
        translation = np.diff(poses[:, :3, 3], axis=0)
        velocity = translation / dt[:, None]
        rates = np.array([rotation_vector(r) for r in relative]) / dt[:, None]
        speed[1:] = np.linalg.norm(velocity, axis=1)
        if n >= 3:
            acceleration[2:] = np.linalg.norm(np.diff(velocity, axis=0), axis=1) / dt[1:]
            angular[2:] = np.linalg.norm(np.diff(rates, axis=0), axis=1) / dt[1:]
    limit = _robust_limit(acceleration[2:], PLAUSIBLE_ACCELERATION)
    angular_limit = _robust_limit(angular[2:], PLAUSIBLE_ANGULAR_ACCELERATION)
    jumps = (acceleration > limit) | (angular > angular_limit)
    degenerate_flags = np.zeros(n, dtype=bool) if degenerate is None else np.asarray(degenerate, dtype=bool)
    health = OdometryHealth(speed, acceleration, angular, jumps, degenerate_flags, limit, angular_limit)
    health.spans = _spans(np.asarray(scan_indices), jumps, degenerate_flags, gap_scans)
    return health


def _spans(indices: np.ndarray, jumps: np.ndarray, degenerate: np.ndarray, gap: int) -> list[UnreliableSpan]:
    # A lone degenerate scan is common and harmless (the local map carries it); a run of them
    # as long as the merging gap is a stretch the odometry guessed through.
    flagged = jumps.copy()
    run_start = None
    for k, d in enumerate(np.append(degenerate, False)):
        if d and run_start is None:
            run_start = k
        elif not d and run_start is not None:
            if k - run_start >= gap:
                flagged[run_start:k] = True
            run_start = None
    spans: list[UnreliableSpan] = []
    last = None
    for k in np.flatnonzero(flagged):
        reasons = []
        if jumps[k]:
            reasons.append("velocity jump")
        if degenerate[k]:
            reasons.append("degenerate registration")
        if last is not None and k - last <= gap:
            span = spans[-1]
            span.last_scan = int(indices[k])
            span.reasons = sorted(set(span.reasons) | set(reasons))
        else:
            spans.append(UnreliableSpan(int(indices[k]), int(indices[k]), reasons))
        last = k
    return spans


@dataclass
class LoopResidual:
    query_id: int
    match_id: int
    chi2: float
    weight: float

    @property
    def consistent(self) -> bool:
        return self.chi2 <= CHI2_6DOF_99 and self.weight >= 0.5


def loop_residuals(poses: np.ndarray, loops: Sequence, informations: Sequence[np.ndarray],
                   weights: Sequence[float] | None = None) -> list[LoopResidual]:
    """Each accepted loop's disagreement with the optimized keyframe ``poses``:
    ``informations[i]`` is the i-th accepted loop's measurement information (as the graph
    used it), ``weights`` the robust optimizer's weight of each."""
    from slam.registration import tangent_offset

    accepted = [edge for edge in loops if edge.accepted]
    residuals = []
    for i, (edge, information) in enumerate(zip(accepted, informations)):
        predicted = np.linalg.inv(poses[edge.match_id]) @ poses[edge.query_id]
        delta = tangent_offset(edge.transform, predicted)
        weight = float(weights[i]) if weights is not None and i < len(weights) else 1.0
        residuals.append(LoopResidual(edge.query_id, edge.match_id, float(delta @ information @ delta), weight))
    return residuals


@dataclass
class BuildHealth:
    """What a build knows about its own reliability."""

    odometry: OdometryHealth
    loops: list[LoopResidual]

    @property
    def inconsistent_loops(self) -> list[LoopResidual]:
        return [loop for loop in self.loops if not loop.consistent]

    @property
    def map_status(self) -> str:
        """``corrected``, ``odometry only`` (no loop accepted) or ``doubtful`` (accepted loops
        the optimized graph still contradicts: the correction itself is in doubt)."""
        if not self.loops:
            return "odometry only"
        return "doubtful" if self.inconsistent_loops else "corrected"

    def warnings(self) -> list[str]:
        lines = [span.describe() for span in self.odometry.spans]
        bad = self.inconsistent_loops
        if bad:
            names = ", ".join(f"{loop.query_id}-{loop.match_id}" for loop in bad[:5])
            more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
            lines.append(
                f"{len(bad)} of {len(self.loops)} accepted loops still disagree with the optimized graph "
                f"({names}{more}): the map is not reliably corrected"
            )
        return lines

    def summary(self) -> dict:
        return {
            "map_status": self.map_status,
            "odometry": self.odometry.summary(),
            "loops": {
                "accepted": len(self.loops),
                "inconsistent": [
                    {"query_id": loop.query_id, "match_id": loop.match_id, "chi2": round(loop.chi2, 3),
                     "weight": round(loop.weight, 4)}
                    for loop in self.inconsistent_loops
                ],
                "chi2_limit": CHI2_6DOF_99,
            },
            "warnings": self.warnings(),
        }


def diagnose_build(
    scan_indices: Sequence[int], stamps_ns: Sequence[int], odometry_poses: np.ndarray,
    degenerate: Sequence[bool], keyframe_poses: np.ndarray, loops: Sequence,
    loop_informations: Sequence[np.ndarray], loop_weights: Sequence[float],
) -> BuildHealth:
    """``assess_odometry`` of the scans and ``loop_residuals`` of the optimized keyframes."""
    return BuildHealth(
        assess_odometry(scan_indices, stamps_ns, odometry_poses, degenerate),
        loop_residuals(keyframe_poses, loops, loop_informations, loop_weights),
    )
