"""The pose graph (GTSAM): odometry between-factors, robust loop factors, Levenberg-Marquardt."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from slam.config import GraphConfig, VerificationConfig
from slam.loops import LoopEdge


@dataclass
class GraphResult:
    poses: np.ndarray  # (K,4,4) optimized keyframe poses
    initial_error: float
    final_error: float
    iterations: int
    loop_weights: list[float] = field(default_factory=list)  # per accepted loop; GNC: 0 = rejected


def loop_covariance(edge: LoopEdge, config: VerificationConfig) -> np.ndarray:
    """Covariance of a loop measurement from its ICP information.

    Open3D's information is summed over correspondences, which are far from independent
    (neighbouring points see the same surface): normalise it per correspondence, scale by the
    residual and assume ``effective_points`` independent ones. The geometry (corridors, rows)
    still shapes it: weakly constrained directions get large variances.
    """
    sigma = max(edge.rmse, 0.05) if np.isfinite(edge.rmse) else 0.1
    information = edge.information * config.effective_points / sigma**2
    information = 0.5 * (information + information.T) + np.eye(6) * 1e-6
    return np.linalg.inv(information)


def odometry_covariance(
    distance: float, angle: float, config: GraphConfig, shape: np.ndarray | None = None
) -> np.ndarray:
    """6x6 covariance (rotation, translation) of the odometry between two keyframes.

    The configured sigmas grow with the distance (and turn) between them; ``shape`` (from
    ``slam.odometry.degeneracy.OdometryUncertainty``) inflates the directions the registrations
    constrained weakly. Without it, or with ``odometry_information: isotropic``, it is diagonal.
    """
    floor = config.odometry_sigma_floor
    sigma_t = max(config.odometry_sigma_translation * distance, floor)
    sigma_r = max(np.radians(config.odometry_sigma_rotation_deg) * max(distance, angle * 5.0), floor)
    sigmas = np.array([sigma_r] * 3 + [sigma_t] * 3)
    if shape is None or config.odometry_information == "isotropic":
        return np.diag(sigmas**2)
    return sigmas[:, None] * shape * sigmas[None, :]


def build_graph(
    odometry_poses: np.ndarray,
    loops: Sequence[LoopEdge],
    config: GraphConfig,
    verification: VerificationConfig,
    robust: bool = True,
    odometry_shapes: Sequence[np.ndarray | None] | None = None,
):
    """The factor graph and initial values (keyframe ``i`` is variable ``i``).

    ``odometry_shapes[i]`` shapes the covariance of the factor from keyframe ``i - 1`` to ``i``
    (see ``odometry_covariance``). ``robust=False`` leaves the loop factors Gaussian (the g2o
    format has no robust kernels).
    """
    import gtsam

    from slam.geometry import rotation_angle

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    prior = gtsam.noiseModel.Diagonal.Sigmas(np.full(6, 1e-6))
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(odometry_poses[0]), prior))
    for i, pose in enumerate(odometry_poses):
        values.insert(i, gtsam.Pose3(pose))
        if i == 0:
            continue
        relative = np.linalg.inv(odometry_poses[i - 1]) @ pose
        shape = odometry_shapes[i] if odometry_shapes is not None else None
        covariance = odometry_covariance(
            float(np.linalg.norm(relative[:3, 3])), rotation_angle(relative), config, shape
        )
        noise = gtsam.noiseModel.Gaussian.Covariance(covariance)
        graph.add(gtsam.BetweenFactorPose3(i - 1, i, gtsam.Pose3(relative), noise))
    for edge in loops:
        if not edge.accepted:
            continue
        noise = gtsam.noiseModel.Gaussian.Covariance(loop_covariance(edge, verification))
        if not robust or config.robust_kernel in ("gnc", "none"):
            pass  # GNC weighs Gaussian factors itself
        elif config.robust_kernel == "cauchy":
            noise = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Cauchy.Create(config.robust_kernel_width), noise
            )
        elif config.robust_kernel == "huber":
            noise = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Huber.Create(config.robust_kernel_width), noise
            )
        graph.add(gtsam.BetweenFactorPose3(edge.match_id, edge.query_id, gtsam.Pose3(edge.transform), noise))
    return graph, values


def optimize(
    odometry_poses: np.ndarray,
    loops: Sequence[LoopEdge],
    config: GraphConfig,
    verification: VerificationConfig,
    odometry_shapes: Sequence[np.ndarray | None] | None = None,
) -> GraphResult:
    """Optimized keyframe poses; without accepted loops the odometry comes back unchanged."""
    import gtsam

    graph, values = build_graph(
        odometry_poses, loops, config, verification, odometry_shapes=odometry_shapes
    )
    initial_error = graph.error(values)
    accepted = sum(1 for edge in loops if edge.accepted)
    if not accepted:
        return GraphResult(np.array(odometry_poses, copy=True), initial_error, initial_error, 0)
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(config.max_iterations)
    weights = [1.0] * accepted
    if config.robust_kernel == "gnc":
        # Graduated non-convexity: starts convex and tightens towards truncated least squares,
        # so a large but true drift correction is not mistaken for an outlier the way a fixed
        # Cauchy/Huber width mistakes it; prior and odometry factors are known inliers.
        params = gtsam.GncLMParams(lm)
        params.setLossType(gtsam.GncLossType.TLS)
        params.setKnownInliers(list(range(len(odometry_poses))))
        optimizer = gtsam.GncLMOptimizer(graph, values, params)
        result = optimizer.optimize()
        weights = [float(w) for w in np.asarray(optimizer.getWeights())[len(odometry_poses):]]
        iterations = -1
    else:
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, lm)
        result = optimizer.optimize()
        iterations = optimizer.iterations()
    poses = np.stack([result.atPose3(i).matrix() for i in range(len(odometry_poses))])
    return GraphResult(poses, initial_error, graph.error(result), iterations, weights)


def write_g2o(
    path: str | Path,
    poses: np.ndarray,
    odometry_poses: np.ndarray,
    loops: Sequence[LoopEdge],
    config: GraphConfig,
    verification: VerificationConfig,
    odometry_shapes: Sequence[np.ndarray | None] | None = None,
) -> None:
    """The graph with the optimized poses as vertices (g2o text format, readable by g2o/GTSAM)."""
    import gtsam

    graph, _ = build_graph(
        odometry_poses, loops, config, verification, robust=False, odometry_shapes=odometry_shapes
    )
    values = gtsam.Values()
    for i, pose in enumerate(poses):
        values.insert(i, gtsam.Pose3(pose))
    gtsam.writeG2o(graph, values, str(path))
