"""The floor each keyframe sees: a plane fitted to its own scans' points below the sensor (its
segments: the metre of travel up to the next keyframe, not the place's many metres, whose
odometry drift would tilt the floor), for the pose graph's floor factors (``graph.floor:
flat``, ``slam.graph.FloorPlane``).

The factors check themselves instead of trusting one fit (docs/gnss.md):

* a fitted plane is the floor only if almost nothing is seen below it (``fit_floor``), and
  the planes tried go through the lowest points: in a corridor a plane slicing both walls
  holds more points than the sparse floor, and was taken for the floor 12-19 degrees off and a
  metre high (the corpus office floor whose map went from 0.066 to 1.38 m);
* the floor is the plane most keyframes agree on, each taken into the map frame by its
  odometry, within what the odometry may have drifted between them (``floor_planes``); a
  keyframe whose fit disagrees gets no factor, and a bag where too few keyframes agree on one
  floor gets none at all;
* the factors are weighed by the fits' own scatter and by the drift this bag shows: the fits of
  keyframes far apart differ by more than those of neighbours by what the odometry drifted,
  and the graph's odometry noise (loose on purpose) is matched by inflating the factors by the
  same ratio (``_scatter``): odometry that did not drift is left alone;
* the graph holds the floor as one plane landmark (``slam.graph``), placed by the keyframes of
  the first metres; while a factor is out of line after the optimization (chi-square in its
  own covariance, the noise measured here), the worst is dropped and the graph solved again
  (``slam.graph``): one at a time, since a gross one drags its neighbours out of line.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from slam.config import GraphConfig
from slam.graph import FloorPlane
from slam.keyframes import Segment
from slam.types import Keyframe

FLOOR_RADIUS_M = 6.0  # the floor near the sensor: the least bent by odometry drift in the place
MIN_FLOOR_POINTS = 30  # a build keeps places at the verification voxel (0.4 m indoors): sparse floors
MAX_TILT_DEG = 35.0  # from the expected up: a steeper plane is a wall or a ramp, not this floor
INLIER_M = 0.05  # a point this close to the plane is on it
BELOW_M = 0.15  # a point this far under a plane was seen through it: the plane is not the floor
MAX_BELOW_SHARE = 0.05  # of the plane's inliers (range noise, a stray reflection)
LOW_BAND_M = 0.4  # the floor's points lie this close above the lowest ones (a 4 deg tilt over 6 m)
SCORED_POINTS = 1500  # of the candidates, and of the points below, that score a RANSAC plane
HYPOTHESES = 100  # RANSAC planes tried
GATE_SIGMAS = 3.0  # agreement between two keyframes' floors: within 3 sigma of their drift and fit
MIN_AGREEING_SHARE = 0.5  # of the keyframes with a fit: fewer agreeing is not one flat floor
# ... and of all the keyframes: floor factors on a few keyframes far apart pull their heights
# through long stretches held by odometry alone, which then bend sideways too (on the corpus,
# a sensor pitched up that saw the floor at 17 of 43 keyframes: z error 0.187 -> 0.172 m,
# horizontal 0.054 -> 0.097 m).
MIN_COVERAGE = 0.5
MIN_AGREEING = 8  # keyframes: fewer agreeing floors are no evidence of one floor
REFERENCE_M = 5.0  # of travel from the first agreeing keyframe: where the floor is in the map frame


@dataclass
class FloorFit:
    """One keyframe's floor: the unit normal (pointing up, sensor frame), the sensor's height
    above it (m), and what the fit rests on: inlier count, their RMS distance to the plane
    and the smaller in-plane spread of the inliers (m^2, the variance along the floor's
    narrow side: a corridor's width)."""

    normal: np.ndarray
    height: float
    inliers: int
    rms: float
    spread: float

    def statistical_sigmas(self) -> tuple[float, float]:
        """(tilt in rad, height in m) std devs of a least-squares plane from these inliers."""
        n = max(self.inliers, 1)
        return self.rms / np.sqrt(n * max(self.spread, 1e-6)), self.rms / np.sqrt(n)


def fit_floor(points: np.ndarray, expected_up: np.ndarray, seed: int = 0,
              radius: float = FLOOR_RADIUS_M, inlier: float = INLIER_M) -> FloorFit | None:
    """The floor in ``points`` (sensor frame), or None: RANSAC over the points within
    ``radius`` horizontally and below the sensor, the plane with most inliers among those with
    (almost) no point below them, refined by least squares on its inliers."""
    up = np.asarray(expected_up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    points = np.asarray(points, dtype=np.float64)
    height = points @ up
    horizontal = np.linalg.norm(points - height[:, None] * up, axis=1)
    near = horizontal < radius
    candidates = points[(height < -0.2) & near]
    if len(candidates) < MIN_FLOOR_POINTS:
        return None
    # Below a floor candidate: any point near the sensor, including the ones above -0.2 m
    # along the expected up (a tilted slice may pass above them).
    others = points[near]
    # The planes tried go through the lowest points (within LOW_BAND_M of the 5th percentile
    # along the expected up): the floor is the lowest surface, and among all the candidates
    # the walls' points outnumber it so that three drawn at random are rarely all floor.
    candidate_heights = candidates @ up
    pool = candidates[candidate_heights < np.percentile(candidate_heights, 5) + LOW_BAND_M]
    if len(pool) < 3:
        return None
    rng = np.random.default_rng(seed)
    # Hypotheses are scored on random subsets (counts scaled back): a keyframe's segments hold
    # some 10,000 points, and the count of a plane's inliers and of the points below it is a
    # share that a few thousand estimate to a few per cent.
    scored = candidates if len(candidates) <= SCORED_POINTS else candidates[rng.choice(len(candidates), SCORED_POINTS, replace=False)]
    under = others if len(others) <= SCORED_POINTS else others[rng.choice(len(others), SCORED_POINTS, replace=False)]
    scale_scored, scale_under = len(candidates) / len(scored), len(others) / len(under)
    # 100 planes through three of the lowest points each, all scored at once.
    triples = pool[rng.integers(0, len(pool), (HYPOTHESES, 3))]  # a repeated point: no normal, dropped
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    valid = lengths > 1e-9
    normals = normals[valid] / lengths[valid, None]
    anchors = triples[valid, 0]
    normals *= np.where(normals @ up < 0, -1.0, 1.0)[:, None]
    upright = np.degrees(np.arccos(np.clip(normals @ up, -1, 1))) <= MAX_TILT_DEG
    normals, anchors = normals[upright], anchors[upright]
    offsets = np.sum(normals * anchors, axis=1)
    counts = np.sum(np.abs(scored @ normals.T - offsets) < inlier, axis=0) * scale_scored
    below = np.sum(under @ normals.T - offsets < -BELOW_M, axis=0) * scale_under
    counts = np.where(below <= MAX_BELOW_SHARE * counts, counts, 0.0)
    best, best_count = None, 0.0
    if len(counts) and counts.max() > 0:
        k = int(np.argmax(counts))
        best, best_count = (normals[k], anchors[k]), float(counts[k])
    if best is None or best_count < MIN_FLOOR_POINTS:
        return None
    normal, centre = best
    for _ in range(2):  # least squares on the inliers, and again on the refined plane's
        inliers = candidates[np.abs((candidates - centre) @ normal) < inlier]
        if len(inliers) < MIN_FLOOR_POINTS:
            return None
        centre = inliers.mean(axis=0)
        _, values, axes = np.linalg.svd(inliers - centre, full_matrices=False)
        normal = axes[-1] if axes[-1] @ up >= 0 else -axes[-1]
    sensor_height = float(-(centre @ normal))
    if sensor_height <= 0:
        return None
    variances = values**2 / len(inliers)
    rms = float(np.sqrt(variances[-1]))
    return FloorFit(normal, sensor_height, len(inliers), rms, float(variances[1]))


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0))


def floor_planes(keyframes: Sequence[Keyframe], poses: np.ndarray, segments: Sequence[Segment],
                 config: GraphConfig | None = None) -> list[FloorPlane]:
    """The floor factors of the keyframes whose fit agrees with the floor most of them see
    (see the module's docstring); [] when no floor is seen or they do not agree on one. The
    expected up of the fits is the first fitted keyframe's floor normal (the sensor's z before
    that), carried to the others by their odometry ``poses``."""
    config = config or GraphConfig()
    own: dict[int, list[np.ndarray]] = {}
    for segment in segments:
        own.setdefault(segment.keyframe_id, []).append(np.asarray(segment.points, dtype=np.float64))
    fits: list[tuple[int, FloorFit]] = []
    reference_up = None
    for i, keyframe in enumerate(keyframes):
        expected = np.array([0.0, 0.0, 1.0]) if reference_up is None else poses[i, :3, :3].T @ reference_up
        points = own.get(keyframe.id)
        fit = fit_floor(np.concatenate(points), expected, seed=i) if points else None
        if fit is None:
            continue
        if reference_up is None:
            reference_up = poses[i, :3, :3] @ fit.normal
        fits.append((i, fit))
    if len(fits) < MIN_AGREEING:
        return []
    index = np.array([i for i, _ in fits])
    normals = np.einsum("kab,kb->ka", poses[index, :3, :3], np.stack([f.normal for _, f in fits]))  # map frame
    positions = poses[index, :3, 3]
    heights = np.array([f.height for _, f in fits])
    travel = np.array([float(keyframes[i].travel) for i in index])
    supporters = _agreeing(normals, positions, heights, travel, config)
    # Again among those, within what they show themselves: their fit noise and drift rate
    # (the graph's drift model, loose on purpose, let fits 30 cm high agree).
    if len(supporters) >= MIN_AGREEING:
        measured = _measured(normals[supporters], positions[supporters], heights[supporters], travel[supporters], config)
        supporters = supporters[_agreeing(normals[supporters], positions[supporters], heights[supporters],
                                          travel[supporters], config, measured)]
    if len(supporters) < max(MIN_AGREEING, MIN_AGREEING_SHARE * len(fits), MIN_COVERAGE * len(keyframes)):
        return []
    seen = np.stack([f.normal for _, f in fits])
    normal_covariance, height_sigma, own_sigmas = _scatter(normals[supporters], positions[supporters], heights[supporters],
                                               seen[supporters], poses[index[supporters], :3, :3],
                                               travel[supporters], _keyframe_step(keyframes), config)
    planes = []
    first_travel = travel[supporters[0]]
    for k in supporters:
        i, fit = fits[k]
        tilt_fit, height_fit = fit.statistical_sigmas()
        planes.append(FloorPlane(int(i), fit.normal, fit.height, landmark=0,
                                 normal_covariance=normal_covariance + tilt_fit**2 * np.eye(3),
                                 sigma_height=float(np.hypot(height_sigma, height_fit)),
                                 reference=own_sigmas if travel[k] - first_travel <= REFERENCE_M else None))
    return planes


def _keyframe_step(keyframes: Sequence[Keyframe]) -> float:
    """The median travel between consecutive keyframes (m)."""
    travel = np.array([float(keyframe.travel) for keyframe in keyframes])
    steps = np.diff(travel)
    return float(np.median(steps)) if len(steps) and np.median(steps) > 0 else 1.0


def _measured(normals: np.ndarray, positions: np.ndarray, heights: np.ndarray, travel: np.ndarray,
              config: GraphConfig) -> tuple[float, float, float, float]:
    """(fit tilt sigma rad, fit height sigma m, tilt drift rate^2, height drift rate^2) these
    fits show (``_noise_and_drift`` over their pairs; fit sigmas never below the configured)."""
    mean_normal = normals.mean(axis=0)
    mean_normal /= np.linalg.norm(mean_normal)
    offsets = heights - positions @ mean_normal
    a, b = _fit_pairs(len(normals))
    apart = np.abs(travel[b] - travel[a])
    tilt_noise, tilt_slope = _noise_and_drift(_angle(normals[a], normals[b]) ** 2, apart, len(normals), lower=False)
    height_noise, height_slope = _noise_and_drift((offsets[b] - offsets[a]) ** 2, apart, len(normals), lower=False)
    return (max(np.radians(config.floor_tilt_sigma_deg), float(np.sqrt(tilt_noise / 4.0))),
            max(config.floor_sigma, float(np.sqrt(height_noise / 2.0))), tilt_slope / 2.0, height_slope)


def _agreeing(normals: np.ndarray, positions: np.ndarray, heights: np.ndarray, travel: np.ndarray,
              config: GraphConfig, measured: tuple[float, float, float, float] | None = None,
              height_margin: float = 0.0) -> np.ndarray:
    """Rows of the fits that agree with the fit most others agree with: both floors, in the map
    frame, within ``GATE_SIGMAS`` of the fits' configured sigmas and the odometry's drift over
    the travel between the two keyframes (the graph's odometry sigmas, a random walk per metre),
    the height of one keyframe above the other's plane including the tilt between the two
    planes over the distance between them. ``height_margin`` (m) widens a fit's height sigma
    (terrain: the bumps and grass of its inlier band)."""
    fit_tilt, fit_height = np.radians(config.floor_tilt_sigma_deg), config.floor_sigma + height_margin
    drift_r = np.radians(config.odometry_sigma_rotation_deg)
    drift_t = config.odometry_sigma_translation
    if measured is not None:  # what the fits show instead (``_measured``)
        fit_tilt, fit_height = measured[0], measured[1] + height_margin
        drift_r, drift_t = np.sqrt(measured[2]), np.sqrt(measured[3])
    apart = np.abs(travel[:, None] - travel[None, :])  # (candidate, other)
    angles = _angle(normals[:, None, :], normals[None, :, :])
    tilt_gate = GATE_SIGMAS * np.sqrt(2 * fit_tilt**2 + drift_r**2 * apart)
    offsets = heights - np.sum(normals * positions, axis=1)  # plane n . x + d = 0 in the map frame
    # other's height above the candidate's plane, against the height it sees
    above = np.einsum("ja,ka->kj", positions, normals) + offsets[:, None]
    distance = np.linalg.norm(positions[None, :, :] - positions[:, None, :], axis=2)
    height_gate = GATE_SIGMAS * np.sqrt(2 * fit_height**2 + drift_t**2 * apart) + np.sin(angles) * distance
    agree = (angles < tilt_gate) & (np.abs(above - heights[None, :]) < height_gate)
    best = int(np.argmax(agree.sum(axis=1)))  # the first of the most supported
    return np.flatnonzero(agree[best])


MAX_PAIRS = 20000  # keyframe pairs for the drift fit (a long bag's are subsampled, seeded)
MAX_INFLATION = 1e4  # of a variance: a floor with no drift to correct still makes a defined factor


def _fit_pairs(count: int) -> tuple[np.ndarray, np.ndarray]:
    """(a, b) every pair of ``count`` fits, at most ``MAX_PAIRS`` of them (seeded choice)."""
    a, b = np.triu_indices(count, k=1)
    if len(a) > MAX_PAIRS:
        chosen = np.random.default_rng(0).choice(len(a), MAX_PAIRS, replace=False)
        a, b = a[chosen], b[chosen]
    return a, b


def _noise_and_drift(differences_sq: np.ndarray, apart: np.ndarray, keyframes: int,
                     lower: bool = True) -> tuple[float, float]:
    """(intercept, slope) of E[difference^2] = intercept + slope * travel apart, by least
    squares on the pairs whose squared difference is under nine times the median (a fit the
    gates let through does not set the scale). The slope is the lower end of its two-sigma
    interval, its standard error that of ``keyframes`` independent samples rather than of the
    pairs (each keyframe is in many): drift the fits cannot show is taken as none
    (``lower=False``: the slope itself). Both clipped at zero."""
    keep = differences_sq <= 9.0 * np.median(differences_sq) + 1e-18
    design = np.column_stack([np.ones(int(keep.sum())), apart[keep]])
    target = differences_sq[keep]
    (intercept, slope), *_ = np.linalg.lstsq(design, target, rcond=None)
    residual = target - design @ np.array([intercept, slope])
    dof = max(len(target) - 2, 1)
    covariance = np.linalg.pinv(design.T @ design) * float(residual @ residual) / dof
    standard_error = float(np.sqrt(max(covariance[1, 1], 0.0) * len(target) / max(keyframes, 1)))
    return max(float(intercept), 0.0), max(float(slope) - (2.0 * standard_error if lower else 0.0), 0.0)


def _scatter(normals: np.ndarray, positions: np.ndarray, heights: np.ndarray, seen: np.ndarray,
             rotations: np.ndarray, travel: np.ndarray, step: float,
             config: GraphConfig) -> tuple[np.ndarray, float, tuple[float, float]]:
    """The agreeing fits' uncertainty as this bag shows it: (3x3 covariance of a fitted normal
    in the sensor frame, height std dev in m, both as weighed against the graph's odometry; and
    (tilt rad, height m) std devs of one fit, not inflated).

    Between two keyframes ``apart`` metres apart the floors (normals, heights above the
    common plane) differ by both fits' errors and by what the odometry drifted between them:
    E[diff^2] = 2 fit variance + drift rate^2 * apart, fitted over the pairs. The graph's
    odometry noise is loose on purpose (``graph.odometry_sigma_*``, loops must be able to
    bend it): the floor factors are inflated by the same ratio, the graph's drift rate over the
    one measured here, so that they weigh against the graph's odometry as the fits weigh against
    this bag's real drift (none measurable: factors that change nothing). The normal's shape
    is its spread about the common floor as the odometry predicts it (``seen - R^T n0``;
    anisotropic: a corridor's narrow floor fixes the roll worst); never below the configured
    sigmas."""
    tilt_min = np.radians(config.floor_tilt_sigma_deg)
    mean_normal = normals.mean(axis=0)
    mean_normal /= np.linalg.norm(mean_normal)
    offsets = heights - positions @ mean_normal
    count = len(normals)
    a, b = _fit_pairs(count)
    apart = np.abs(travel[b] - travel[a])
    # Normals: E[angle^2] = 4 sigma^2 + 2 rate^2 apart (two axes); heights: 2 sigma^2 + rate^2 apart.
    tilt_noise, tilt_slope = _noise_and_drift(_angle(normals[a], normals[b]) ** 2, apart, count)
    height_noise, height_slope = _noise_and_drift((offsets[b] - offsets[a]) ** 2, apart, count)
    tilt_rate_sq, height_rate_sq = tilt_slope / 2.0, height_slope
    # The graph's sigmas grow linearly with a step's length d: over L metres of d-metre steps
    # its variance is sigma^2 d L, a drift rate^2 of sigma^2 d per metre.
    graph_tilt_sq = np.radians(config.odometry_sigma_rotation_deg) ** 2 * step
    graph_height_sq = config.odometry_sigma_translation**2 * step
    tilt_inflation = min(MAX_INFLATION, max(1.0, graph_tilt_sq / max(tilt_rate_sq, 1e-18)))
    height_inflation = min(MAX_INFLATION, max(1.0, graph_height_sq / max(height_rate_sq, 1e-18)))
    predicted = np.einsum("kba,kb->ka", rotations, np.broadcast_to(mean_normal, normals.shape))
    residuals = seen - predicted
    centred = residuals - np.median(residuals, axis=0)
    spread = np.linalg.norm(centred, axis=1)
    kept = residuals[spread <= 3.0 * np.median(spread) + 1e-12]
    shape = np.cov(kept.T) if len(kept) >= 3 else np.zeros((3, 3))
    per_axis = max(tilt_min**2, tilt_noise / 4.0)
    shape = shape * (per_axis / max(np.trace(shape) / 2.0, 1e-18)) if np.trace(shape) > 0 else per_axis * np.eye(3)
    covariance = (shape + tilt_min**2 * np.eye(3)) * tilt_inflation
    height = max(config.floor_sigma**2, height_noise / 2.0) * height_inflation
    own = (float(np.sqrt(per_axis + tilt_min**2)), float(np.sqrt(max(config.floor_sigma**2, height_noise / 2.0))))
    return covariance, float(np.sqrt(height)), own


