"""Self-diagnosis of a build: where the odometry is doubtful, and loops the optimized graph
still disagrees with.

A map that may be wrong must say where and why. Two checks, each from the build's own
estimates rather than from tuned world constants:

- **odometry**: per scan, the speed and the jump in velocity against the bag's own motion
  (a robust z-score of the acceleration, never below what a ground vehicle or a walker can
  do), and the registration's fit and degeneracy where the backend measured them. Scans
  that show an error (a jump, a run of poorly matched scans) close together form the spans
  reported as "odometry unreliable between scans i and j"; runs of degenerate scans, a risk
  rather than an error (a vineyard row is degenerate by the information's ratio and tracks
  well), are reported apart as weakly constrained. Loops with a place made in an unreliable
  span are rejected before the graph (``reject_unsound_loops``).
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

# What a ground vehicle braking hard reaches; a jump in velocity beyond both this and the
# bag's own spread is not motion but a registration error. (A walker's sway turns the sensor
# faster than the angular limit: the bag's own spread then decides, unless the odometry is
# lost throughout, ``_lost_throughout``.)
PLAUSIBLE_ACCELERATION = 9.81  # m/s^2
PLAUSIBLE_ANGULAR_ACCELERATION = 2 * np.pi  # rad/s^2
# Shortest time a velocity is measured over (``_baseline``).
VELOCITY_BASELINE = 0.1  # s
# 99 % of the chi-square distribution with 6 degrees of freedom.
CHI2_6DOF_99 = 16.81
# The reason (loops.csv) and the gate (map merge) of a loop left out by ``reject_unsound_loops``.
UNSOUND_REASON = "place made on unreliable odometry"


@dataclass
class UnreliableSpan:
    first_scan: int
    last_scan: int
    reasons: list[str]

    def describe(self) -> str:
        return f"odometry unreliable between scans {self.first_scan} and {self.last_scan} ({', '.join(self.reasons)})"



@dataclass
class WeakSpan(UnreliableSpan):
    """A run of degenerate registrations: no error seen, but drift along the weak direction
    (a corridor's or a row's axis) would not show in any of the checks."""

    def describe(self) -> str:
        return (f"registration weakly constrained between scans {self.first_scan} and {self.last_scan} "
                f"({', '.join(self.reasons)}): drift along its weak direction would go unseen")


@dataclass
class OdometryHealth:
    speed: np.ndarray  # (N,) m/s, per scan (0 for the first)
    acceleration: np.ndarray  # (N,) m/s^2, the jump in velocity at each scan
    angular_acceleration: np.ndarray  # (N,) rad/s^2
    velocity_jump: np.ndarray  # (N,) bool
    degenerate: np.ndarray  # (N,) bool (False where not measured)
    acceleration_limit: float
    angular_acceleration_limit: float
    inlier_share: np.ndarray | None = None  # (N,) the registration's matched share (NaN: not reported)
    guess_deviation: np.ndarray | None = None  # (N,) m, registration against the prediction (NaN: none)
    poor_fit: np.ndarray | None = None  # (N,) bool: inlier share far below the bag's own
    inlier_share_floor: float | None = None
    position_noise: float = 0.0  # m, ``position_noise`` of the poses
    resolution: float = 0.0  # m, the map voxel the noise is compared with (``_lost_throughout``)
    spans: list[UnreliableSpan] = field(default_factory=list)
    weak_spans: list[WeakSpan] = field(default_factory=list)

    def unreliable_within(self, first_scan: int, last_scan: int) -> list[UnreliableSpan]:
        """The unreliable spans with a scan from ``first_scan`` to ``last_scan`` (input indices)."""
        return [span for span in self.spans if span.first_scan <= last_scan and span.last_scan >= first_scan]

    def place_spans(self, place_windows: Sequence[tuple[int, int]]) -> list[list[UnreliableSpan]]:
        """Per keyframe, the unreliable spans its place holds scans of; ``place_windows``: its
        first and last scan (``slam.keyframes.place_scan_windows``). A place with any is
        *unsound*: ``reject_unsound_loops``, and map.db's ``unsound_places``."""
        return [self.unreliable_within(first, last) for first, last in place_windows]

    def summary(self) -> dict:
        def quantiles(values: np.ndarray | None) -> dict | None:
            if values is None or not np.isfinite(values).any():
                return None
            finite = values[np.isfinite(values)]
            return {key: round(float(np.percentile(finite, q)), 4) for key, q in (("min", 0), ("p05", 5),
                                                                                ("median", 50), ("p95", 95),
                                                                                ("max", 100))}

        return {
            "velocity_jumps": int(self.velocity_jump.sum()),
            "degenerate_scans": int(self.degenerate.sum()),
            "poor_fit_scans": int(self.poor_fit.sum()) if self.poor_fit is not None else 0,
            "max_speed_mps": round(float(self.speed.max()), 3) if len(self.speed) else 0.0,
            "acceleration_limit_mps2": round(self.acceleration_limit, 3),
            "angular_acceleration_limit_radps2": round(self.angular_acceleration_limit, 3),
            "inlier_share": quantiles(self.inlier_share),
            "inlier_share_floor": None if self.inlier_share_floor is None else round(self.inlier_share_floor, 4),
            "guess_deviation_m": quantiles(self.guess_deviation),
            "position_noise_m": round(self.position_noise, 4),
            "map_voxel_m": round(self.resolution, 4),
            "unreliable": [
                {"first_scan": s.first_scan, "last_scan": s.last_scan, "reasons": s.reasons} for s in self.spans
            ],
            "weakly_constrained": [
                {"first_scan": s.first_scan, "last_scan": s.last_scan, "reasons": s.reasons} for s in self.weak_spans
            ],
        }


def _robust_limit(values: np.ndarray, floor: float, lost: bool) -> float:
    """median + 8 scaled MADs of ``values``, at least ``floor``: far outside the bag's own
    motion and beyond what the platform can do. A bag whose odometry is ``lost`` throughout
    has no "own motion" to compare with, and is then held to ``floor`` alone."""
    if len(values) == 0 or lost:
        return floor
    median = float(np.median(values))
    mad = 1.4826 * float(np.median(np.abs(values - median)))
    return max(floor, median + 8.0 * mad)


def position_noise(poses: np.ndarray) -> float:
    """(m) The odometry's scan-to-scan position noise: from the second differences of the
    positions at the scan period, per axis 1.4826 MAD / sqrt(6) (a second difference of
    independent noise has 6 times its variance), the three axes' root sum of squares. Robust
    to the few scans that jump; real motion adds its acceleration times the period squared
    (the simulator's walkers and vehicles: at most 0.017 m in truth)."""
    positions = np.asarray(poses)[:, :3, 3]
    if len(positions) < 3:
        return 0.0
    second = positions[2:] - 2.0 * positions[1:-1] + positions[:-2]
    mad = 1.4826 * np.median(np.abs(second - np.median(second, axis=0)), axis=0)
    return float(np.sqrt(np.sum((mad / np.sqrt(6.0)) ** 2)))


def _lost_throughout(noise: float, resolution: float) -> bool:
    """Whether the odometry places the median scan worse than the map's resolution: then the
    bag's own spread of jumps is its registration noise, not its motion, and cannot tell a
    jump from the rest (the bag is held to the platform limits alone). Odometry that jitters
    by less than a map voxel scan to scan (a few centimetres, registration along a row) makes
    a sound map, and its jumps are judged against that jitter."""
    return noise > resolution


def _inlier_floor(shares: np.ndarray) -> float | None:
    """median - 8 scaled MADs of the bag's inlier shares, at most half the median: a scan
    matched that poorly is far outside what registration achieves in this scene (open or
    narrow-field scenes never reach a fixed share), and loses most of its support."""
    finite = shares[np.isfinite(shares)]
    if len(finite) < 10:
        return None
    median = float(np.median(finite))
    mad = 1.4826 * float(np.median(np.abs(finite - median)))
    return min(0.5 * median, median - 8.0 * mad)


def _baseline(stamps: np.ndarray) -> int:
    """Scans between the poses a velocity is measured over: at least ``VELOCITY_BASELINE``
    seconds, so that the noise of a jump in velocity (pose noise over the baseline squared)
    is the same at 10 and 20 Hz."""
    if len(stamps) < 2:
        return 1
    period = float(np.median(np.diff(stamps))) * 1e-9
    return max(1, int(np.ceil(VELOCITY_BASELINE / period - 1e-6))) if period > 0 else 1


def assess_odometry(
    scan_indices: Sequence[int], stamps_ns: Sequence[int], poses: np.ndarray,
    degenerate: Sequence[bool] | None = None, gap_scans: int = 10,
    inlier_share: Sequence[float | None] | None = None, guess_deviation: Sequence[float | None] | None = None,
    *, resolution: float,
) -> OdometryHealth:
    """The odometry's health per scan; flagged scans within ``gap_scans`` of each other are
    merged into spans, each named by the input's scan indices (degenerate runs into weak
    spans, the same way).

    A jump in velocity at scan i compares the velocity over the ``_baseline`` k scans up to it
    with that over the k scans before those; ``inlier_share`` and ``guess_deviation`` (None
    entries: not measured) are the backend's per-scan fit and its disagreement with the
    constant-velocity prediction; ``resolution`` is the map voxel (m), the scale at which
    the odometry's scan-to-scan noise makes it lost throughout (``_lost_throughout``)."""
    poses = np.asarray(poses)
    n = len(poses)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    speed = np.zeros(n)
    acceleration = np.zeros(n)
    angular = np.zeros(n)
    k = _baseline(stamps)
    if n >= 2:
        dt = np.maximum(np.diff(stamps) * 1e-9, 1e-6)
        speed[1:] = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) / dt
        if n >= 2 * k + 1:
            span = np.maximum((stamps[k:] - stamps[:-k]) * 1e-9, 1e-6)
            velocity = (poses[k:, :3, 3] - poses[:-k, :3, 3]) / span[:, None]  # over [i-k, i], at i
            relative = np.einsum("nji,njk->nik", poses[:-k, :3, :3], poses[k:, :3, :3])
            rates = np.array([rotation_vector(r) for r in relative]) / span[:, None]
            # At scan i >= 2k, the scan whose pose completes it: velocity over [i-k, i] against
            # that over [i-2k, i-k].
            between = np.maximum((stamps[2 * k:] - stamps[:-2 * k]) * 1e-9 / 2.0, 1e-6)
            acceleration[2 * k:] = np.linalg.norm(velocity[k:] - velocity[:-k], axis=1) / between
            angular[2 * k:] = np.linalg.norm(rates[k:] - rates[:-k], axis=1) / between
    measured = acceleration[acceleration > 0]
    noise = position_noise(poses)
    lost = _lost_throughout(noise, resolution)
    limit = _robust_limit(measured, PLAUSIBLE_ACCELERATION, lost)
    angular_limit = _robust_limit(angular[angular > 0], PLAUSIBLE_ANGULAR_ACCELERATION, lost)
    jumps = (acceleration > limit) | (angular > angular_limit)
    degenerate_flags = np.zeros(n, dtype=bool) if degenerate is None else np.asarray(degenerate, dtype=bool)
    shares = _optional(inlier_share, n)
    deviations = _optional(guess_deviation, n)
    floor = _inlier_floor(shares) if shares is not None else None
    poor = (shares < floor) if floor is not None else np.zeros(n, dtype=bool)
    health = OdometryHealth(speed, acceleration, angular, jumps, degenerate_flags, limit, angular_limit,
                            shares, deviations, poor, floor, noise, float(resolution))
    indices = np.asarray(scan_indices)
    # A jump at scan i is between the velocity over [i-2k, i-k] and that over [i-k, i]: the
    # pose in error may be any of the last k before i too (one scan registered 10 deg off
    # jumps most at the scan after it), so those are in the span with it.
    implicated = jumps.copy()
    for back in range(1, k + 1):
        implicated[:-back] |= jumps[back:]
    health.spans = _spans(indices, {"velocity jump": implicated, "few points matched": _runs(poor, gap_scans)},
                          gap_scans)
    if lost:
        for span in health.spans:
            span.reasons.append(f"scan-to-scan noise {noise:.3f} m > map voxel {resolution:.3f} m")
    health.weak_spans = _spans(indices, {"degenerate registration": _runs(degenerate_flags, gap_scans)}, gap_scans,
                               WeakSpan)
    return health


def _optional(values: Sequence[float | None] | None, n: int) -> np.ndarray | None:
    if values is None:
        return None
    array = np.array([np.nan if v is None else float(v) for v in values], dtype=float)
    if len(array) != n:
        raise ValueError(f"{len(array)} per-scan values for {n} scans")
    return array


def _runs(weak: np.ndarray, gap: int) -> np.ndarray:
    """``weak`` kept only in runs of at least ``gap`` consecutive scans. A lone weak scan
    (degenerate, or matched poorly) is common and harmless: the local map carries it. A run
    as long as the merging gap is a stretch the odometry guessed through."""
    kept = np.zeros(len(weak), dtype=bool)
    run_start = None
    for k, w in enumerate(np.append(weak, False)):
        if w and run_start is None:
            run_start = k
        elif not w and run_start is not None:
            if k - run_start >= gap:
                kept[run_start:k] = True
            run_start = None
    return kept


def _spans(indices: np.ndarray, flags: dict[str, np.ndarray], gap: int,
           kind: type[UnreliableSpan] = UnreliableSpan) -> list[UnreliableSpan]:
    """Scans flagged for any of ``flags`` (reason -> per-scan bool) within ``gap`` scans of
    each other, merged into spans (of ``kind``) named by ``indices``."""
    flagged = np.zeros(len(indices), dtype=bool)
    for values in flags.values():
        flagged |= values
    spans: list[UnreliableSpan] = []
    last = None
    for k in np.flatnonzero(flagged):
        reasons = [reason for reason, values in flags.items() if values[k]]
        if last is not None and k - last <= gap:
            span = spans[-1]
            span.last_scan = int(indices[k])
            span.reasons = sorted(set(span.reasons) | set(reasons))
        else:
            spans.append(kind(int(indices[k]), int(indices[k]), reasons))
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


def _loop_names(pairs: Sequence[tuple[int, int]]) -> str:
    """``query-match`` of the first five (query_id, match_id) pairs, and how many more."""
    names = ", ".join(f"{query}-{match}" for query, match in pairs[:5])
    return names + (f" and {len(pairs) - 5} more" if len(pairs) > 5 else "")


def reject_unsound_loops(loops: Sequence, place_spans: Sequence[Sequence[UnreliableSpan]]) -> list:
    """Reject (``accepted = False``, with the reason) every accepted ``slam.types.LoopEdge``
    one of whose places holds scans of an unreliable odometry span, and return them.
    ``place_spans``: per keyframe id, the spans its place holds scans of
    (``OdometryHealth.place_spans``).

    A place is the scans of its last metres laid out by the odometry, and a loop is verified
    by registering two places and by its agreement with the odometry between them: a place
    laid out in part by odometry in error is smeared, and ICP onto it measures the error. On
    the corpus: seed 1005's four loops between places made on its noisy odometry slide back
    to the odometry's relative pose when started from the truth's (0.3-0.8 m, 3-7 deg off
    it); fresh seed 5171539's loop from a keyframe just past a 21 deg slip, whose place holds
    the slip, is 21 deg off. Loop closure corrects what lies *between* two sound places, so
    an unreliable stretch is still corrected by loops around it. Runs of degenerate scans
    (``WeakSpan``: a risk, not an error seen) do not reject. (The spans are the whole bag's,
    known once it is tracked; candidates the loop detector skipped as next to a loop left out
    here are not tried again.)"""
    rejected = []
    for edge in loops:
        if not edge.accepted:
            continue
        spans = sorted({(span.first_scan, span.last_scan) for keyframe in (edge.query_id, edge.match_id)
                        for span in place_spans[keyframe]})
        if spans:
            edge.accepted = False
            edge.reason = f"{UNSOUND_REASON} (scans " + ", ".join(f"{a}-{b}" for a, b in spans) + ")"
            rejected.append(edge)
    return rejected


@dataclass
class BuildHealth:
    """What a build knows about its own reliability."""

    odometry: OdometryHealth
    loops: list[LoopResidual]
    # (query_id, match_id) of the loops ``reject_unsound_loops`` took out before the graph.
    unsound_loops: Sequence[tuple[int, int]] = ()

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
        lines += [span.describe() for span in self.odometry.weak_spans]
        bad = self.inconsistent_loops
        if bad:
            lines.append(
                f"{len(bad)} of {len(self.loops)} accepted loops still disagree with the optimized graph "
                f"({_loop_names([(loop.query_id, loop.match_id) for loop in bad])}): the map is not reliably corrected"
            )
        if self.unsound_loops:
            lines.append(
                f"{len(self.unsound_loops)} verified loops left out because a place of theirs was made where the "
                f"odometry is unreliable ({_loop_names(list(self.unsound_loops))}): no check can tell them from the "
                "odometry's own error"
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
                "rejected_on_unreliable_odometry": [
                    {"query_id": int(q), "match_id": int(m)} for q, m in self.unsound_loops
                ],
                "chi2_limit": CHI2_6DOF_99,
            },
            "warnings": self.warnings(),
        }
