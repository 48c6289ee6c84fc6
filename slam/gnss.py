"""GNSS fixes as pose-graph priors: which fixes are used, the ENU frame, outlier screening.

The steps (``gnss_priors`` then ``screen_outliers``, both called by ``map build``):

1. Fixes without a fix (status -1), with a horizontal std dev above ``gnss.max_sigma``
   (``gnss.unknown_sigma`` when the message gives no covariance), not finite, or outside the
   scans' time span are dropped, and the rest thinned to one per ``gnss.min_interval``.
2. They go into the local ENU frame of ``gnss.origin`` (default: the first usable fix).
3. The odometry is interpolated at each fix's stamp (fixes are not at keyframe stamps): the
   antenna (``gnss.lever_arm``, LiDAR frame) becomes a point of the keyframe before the fix.
4. The map -> ENU transform starts from a rigid fit of those points to the fixes.
   Those less precise than ``gnss.white_sigma`` have their covariances scaled by the fixes
   within ``gnss.correlation_time``: errors that stay alike for tens of seconds (RTK float)
   must not count as independent.
5. Screening: the odometry chain with the fixes alone is optimized (``gnss.robust_kernel``,
   then Cauchy from there); a fix further from it than its covariance allows
   (``gnss.outlier_chi2``) and than ``gnss.outlier_distance`` disagrees with the odometry
   (multipath, a jump) and is dropped; repeated until none is left. The rest are the priors
   of the build's graph.

The map frame stays the first scan's: the graph is solved in ENU and taken back to it, and the
map -> ENU transform comes out of the same optimization (``slam.graph.optimize``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from slam.config import GnssConfig, GraphConfig, VerificationConfig
from slam.geodesy import EnuFrame
from slam.graph import PositionPrior, PositionPriors
from slam.io.gnss import STATUS_NO_FIX, COVARIANCE_TYPE_UNKNOWN, GnssFixes

MIN_SPREAD_M = 0.5  # the fixes must span a plane this wide (2nd principal std dev) to fix a rotation


@dataclass
class GnssSetup:
    """The fixes a build uses, in the ENU frame of ``frame``."""

    fixes: GnssFixes
    frame: EnuFrame
    priors: list[PositionPrior]
    used: np.ndarray  # (P,) index into fixes of each prior
    reported: np.ndarray  # (P,3,3) each prior's covariance as its fix reports it (screening)
    map_to_enu: np.ndarray  # (4,4) initial
    dropped: dict[str, int]
    outliers: list[dict] = field(default_factory=list)

    def position_priors(self, kernel: str, width: float, map_to_enu: np.ndarray | None = None) -> PositionPriors:
        return PositionPriors(self.priors, self.map_to_enu if map_to_enu is None else map_to_enu, kernel, width)


def _horizontal_sigma(fixes: GnssFixes, config: GnssConfig) -> np.ndarray:
    variances = np.maximum(fixes.covariance[:, 0, 0], fixes.covariance[:, 1, 1])
    sigma = np.sqrt(np.maximum(variances, 0.0))
    return np.where(fixes.covariance_type == COVARIANCE_TYPE_UNKNOWN, config.unknown_sigma, sigma)


def _covariances(fixes: GnssFixes, config: GnssConfig) -> np.ndarray:
    """(N,3,3) positive-definite ENU covariances (unknown ones: ``unknown_sigma``, vertical x2)."""
    out = fixes.covariance.copy()
    unknown = fixes.covariance_type == COVARIANCE_TYPE_UNKNOWN
    out[unknown] = np.diag([config.unknown_sigma**2] * 2 + [(2 * config.unknown_sigma) ** 2])
    out = 0.5 * (out + np.transpose(out, (0, 2, 1)))
    out += np.eye(3) * 1e-6  # 1 mm: a reported zero variance would be infinite information
    return out


def gnss_priors(
    fixes: GnssFixes,
    config: GnssConfig,
    scan_stamps_ns: np.ndarray,
    scan_poses: np.ndarray,
    keyframe_stamps_ns: np.ndarray,
    keyframe_poses: np.ndarray,
) -> tuple[GnssSetup | None, str | None]:
    """The usable fixes as position priors, or (None, why not)."""
    from slam.evaluation import umeyama
    from slam.geometry import interpolate_poses

    dropped: dict[str, int] = {}

    def drop(mask: np.ndarray, reason: str) -> np.ndarray:
        dropped[reason] = int(np.sum(mask)) + dropped.get(reason, 0)
        return ~mask

    keep = np.ones(len(fixes), dtype=bool)
    keep &= drop(fixes.status <= STATUS_NO_FIX, "no_fix")
    finite = np.isfinite(fixes.geodetic).all(axis=1) & np.isfinite(fixes.covariance).all(axis=(1, 2))
    keep &= drop(keep & ~finite, "not_finite")
    sigma = _horizontal_sigma(fixes, config)
    keep &= drop(keep & (sigma > config.max_sigma), "large_covariance")
    stamps = fixes.stamps_ns
    inside = (stamps >= scan_stamps_ns[0]) & (stamps <= scan_stamps_ns[-1])
    keep &= drop(keep & ~inside, "outside_scans")
    thinned = np.zeros(len(fixes), dtype=bool)
    last = None
    for i in np.flatnonzero(keep):
        if last is not None and (stamps[i] - last) * 1e-9 < config.min_interval:
            thinned[i] = True
        else:
            last = stamps[i]
    keep &= drop(thinned, "thinned")
    used = np.flatnonzero(keep)
    if len(used) < config.min_fixes:
        return None, f"{len(used)} usable GNSS fixes on {fixes.topic} (fewer than gnss.min_fixes = {config.min_fixes}): GNSS unused"
    origin = config.origin if config.origin is not None else tuple(float(v) for v in fixes.geodetic[used[0]])
    frame = EnuFrame(*origin)
    enu = frame.to_enu(fixes.geodetic[used, 0], fixes.geodetic[used, 1], fixes.geodetic[used, 2])
    covariances = reported = _covariances(fixes, config)[used]
    if config.correlation_time > 0:
        # Correlated errors: n fixes of one stretch do not average their error down n-fold.
        times = stamps[used] * 1e-9
        half = config.correlation_time / 2
        alike = np.searchsorted(times, times + half, side="right") - np.searchsorted(times, times - half, side="left")
        correlated = sigma[used] > config.white_sigma
        covariances = covariances * np.where(correlated, alike, 1)[:, None, None]
    t0 = scan_stamps_ns[0]
    at_fix = interpolate_poses((scan_stamps_ns - t0) * 1e-9, scan_poses, (stamps[used] - t0) * 1e-9)
    lever = np.append(np.asarray(config.lever_arm, dtype=np.float64), 1.0)
    antenna_map = (at_fix @ lever)[:, :3]
    owner = np.clip(np.searchsorted(keyframe_stamps_ns, stamps[used], side="right") - 1, 0, len(keyframe_stamps_ns) - 1)
    points = ((np.linalg.inv(keyframe_poses[owner]) @ at_fix) @ lever)[:, :3]
    centred = enu - enu.mean(axis=0)
    spread = np.linalg.svd(centred, compute_uv=False) / np.sqrt(len(enu))
    if spread[1] < MIN_SPREAD_M:
        return None, (f"the GNSS fixes on {fixes.topic} lie along a line ({spread[1]:.2f} m across): "
                      "they cannot orient the map, GNSS unused")
    map_to_enu = umeyama(antenna_map, enu)
    priors = [PositionPrior(int(k), p, z, c) for k, p, z, c in zip(owner, points, enu, covariances)]
    return GnssSetup(fixes, frame, priors, used, reported, map_to_enu, dropped), None


def prior_residuals(priors, poses: np.ndarray, map_to_enu: np.ndarray,
                    covariances: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(distances (m), squared Mahalanobis distances in ``covariances``, default the priors')
    of each prior from the trajectory."""
    if not priors:
        return np.zeros(0), np.zeros(0)
    keys = np.array([p.keyframe for p in priors])
    points = np.stack([p.point for p in priors])
    predicted = np.einsum("nij,nj->ni", poses[keys, :3, :3], points) + poses[keys, :3, 3]
    predicted = predicted @ map_to_enu[:3, :3].T + map_to_enu[:3, 3]
    residual = predicted - np.stack([p.position for p in priors])
    if covariances is None:
        covariances = np.stack([p.covariance for p in priors])
    mahalanobis = np.einsum("ni,ni->n", residual, np.linalg.solve(covariances, residual[..., None])[..., 0])
    return np.linalg.norm(residual, axis=1), mahalanobis


def screen_outliers(
    setup: GnssSetup,
    keyframe_poses: np.ndarray,
    odometry_shapes,
    config: GnssConfig,
    graph: GraphConfig,
    verification: VerificationConfig,
    rounds: int = 4,
) -> None:
    """Drop the fixes that disagree with the odometry (step 5 of the module doc); each goes
    to ``setup.outliers`` with its stamp, its distance from the fitted trajectory and its
    standard deviation. ``setup.map_to_enu`` becomes the fitted one.

    The first fit (``gnss.robust_kernel``, convex for Huber) corrects the odometry's drift;
    the checks then follow Cauchy fits started from it, whose influence vanishes for fixes
    metres off, so that a burst of multipath does not drag the trajectory and make its good
    neighbours look like outliers."""
    from slam.graph import optimize

    chain = graph.model_copy(update={"robust_kernel": "none"})
    result = optimize(
        keyframe_poses, [], chain, verification, odometry_shapes,
        positions=setup.position_priors(config.robust_kernel, config.robust_kernel_width),
    )
    for _ in range(rounds):
        result = optimize(
            keyframe_poses, [], chain, verification, odometry_shapes,
            positions=setup.position_priors("cauchy", 1.0, result.map_to_prior), initial_poses=result.poses,
        )
        distance, mahalanobis = prior_residuals(setup.priors, result.poses, result.map_to_prior, setup.reported)
        setup.map_to_enu = result.map_to_prior
        bad = (mahalanobis > config.outlier_chi2) & (distance > config.outlier_distance)
        if not bad.any():
            break
        for i in np.flatnonzero(bad):
            fix = int(setup.used[i])
            setup.outliers.append({
                "stamp_ns": int(setup.fixes.stamps_ns[fix]),
                "distance_m": round(float(distance[i]), 3),
                "sigma_m": round(float(np.sqrt(setup.reported[i][0, 0])), 3),
                "latitude_deg": float(setup.fixes.geodetic[fix, 0]),
                "longitude_deg": float(setup.fixes.geodetic[fix, 1]),
            })
        setup.priors = [p for p, b in zip(setup.priors, bad) if not b]
        setup.used = setup.used[~bad]
        setup.reported = setup.reported[~bad]
        if len(setup.priors) < config.min_fixes:
            break
    setup.outliers.sort(key=lambda item: item["stamp_ns"])


def georeference(setup: GnssSetup, map_to_enu: np.ndarray, map_points: np.ndarray) -> dict:
    """summary.json's ``gnss.frame`` and ``georeference`` (``pipelines.export.Georeference``:
    map -> UTM, the affine fit over the map's extent)."""
    corners = (np.array([map_points.min(axis=0), map_points.max(axis=0)]) if len(map_points)
               else np.zeros((2, 3)))
    box = corners @ map_to_enu[:3, :3].T + map_to_enu[:3, 3]
    enu_to_utm, residual = setup.frame.enu_to_utm(np.array([box.min(axis=0), box.max(axis=0)]))
    frame = {
        "origin": setup.frame.to_json(),
        "utm_zone": setup.frame.utm_zone,
        "utm_epsg": setup.frame.utm_epsg,
        "map_to_enu": np.round(map_to_enu, 9).tolist(),
        "enu_to_utm_fit_residual_m": round(residual, 4),
    }
    return {"frame": frame, "georeference": {"crs": f"EPSG:{setup.frame.utm_epsg}",
                                              "map_to_crs": (enu_to_utm @ map_to_enu).tolist()}}


def trajectory_geojson(frame: EnuFrame, map_to_enu: np.ndarray, stamps_ns: np.ndarray, poses: np.ndarray,
                       outliers: list[dict]) -> dict:
    """The trajectory as a GeoJSON LineString (RFC 7946: WGS84 longitude, latitude, height),
    and the outlier fixes as points."""
    positions = poses[:, :3, 3] @ map_to_enu[:3, :3].T + map_to_enu[:3, 3]
    geodetic = frame.to_geodetic(positions)
    line = [[round(float(lon), 8), round(float(lat), 8), round(float(h), 3)] for lat, lon, h in geodetic]
    features = [{
        "type": "Feature",
        "geometry": {"type": "LineString", "coordinates": line},
        "properties": {"name": "trajectory", "first_stamp_ns": int(stamps_ns[0]), "last_stamp_ns": int(stamps_ns[-1]),
                       "poses": len(line)},
    }]
    for outlier in outliers:
        features.append({
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": [outlier["longitude_deg"], outlier["latitude_deg"]]},
            "properties": {"name": "gnss outlier", "stamp_ns": outlier["stamp_ns"], "distance_m": outlier["distance_m"]},
        })
    return {"type": "FeatureCollection", "features": features}
