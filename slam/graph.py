"""The pose graph (GTSAM): odometry between-factors, robust loop factors, Levenberg-Marquardt
or graduated non-convexity; of one session (`optimize`) or several (`optimize_sessions`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from slam.config import GraphConfig, VerificationConfig
from slam.types import LoopEdge


@dataclass
class GraphResult:
    poses: np.ndarray  # (K,4,4) optimized keyframe poses
    initial_error: float
    final_error: float
    iterations: int
    loop_weights: list[float] = field(default_factory=list)  # per accepted loop; GNC: 0 = rejected


def loop_covariance(edge: LoopEdge, config: VerificationConfig) -> np.ndarray:
    """Covariance of a loop measurement: the inverse of its ICP information as
    ``slam.registration.measurement_information`` scales it (corridors and rows keep their
    weakly constrained directions: large variances along them)."""
    from slam.registration import Alignment, measurement_information

    alignment = Alignment(edge.transform, edge.fitness, edge.rmse, 0, edge.information)
    return np.linalg.inv(measurement_information(alignment, config))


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


def _add_chain(
    graph, values, base: int, odometry_poses: np.ndarray, initial_poses: np.ndarray,
    config: GraphConfig, odometry_shapes: Sequence[np.ndarray | None] | None = None,
) -> int:
    """Keyframes ``base..base+K-1`` (initial values ``initial_poses``) and the between factors
    of their odometry: the one noise model of every session's chain (``odometry_covariance``).
    Returns the number of factors added."""
    import gtsam

    from slam.geometry import rotation_angle

    for i, pose in enumerate(initial_poses):
        values.insert(base + i, gtsam.Pose3(pose))
    for i in range(1, len(odometry_poses)):
        relative = np.linalg.inv(odometry_poses[i - 1]) @ odometry_poses[i]
        shape = odometry_shapes[i] if odometry_shapes is not None else None
        covariance = odometry_covariance(
            float(np.linalg.norm(relative[:3, 3])), rotation_angle(relative), config, shape
        )
        noise = gtsam.noiseModel.Gaussian.Covariance(covariance)
        graph.add(gtsam.BetweenFactorPose3(base + i - 1, base + i, gtsam.Pose3(relative), noise))
    return max(len(odometry_poses) - 1, 0)


def _loop_noise(edge: LoopEdge, config: GraphConfig, verification: VerificationConfig, robust: bool):
    import gtsam

    noise = gtsam.noiseModel.Gaussian.Covariance(loop_covariance(edge, verification))
    if not robust or config.robust_kernel in ("gnc", "none"):
        return noise  # GNC weighs Gaussian factors itself
    if config.robust_kernel == "cauchy":
        kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(config.robust_kernel_width)
    else:
        kernel = gtsam.noiseModel.mEstimator.Huber.Create(config.robust_kernel_width)
    return gtsam.noiseModel.Robust.Create(kernel, noise)


def _anchor(graph, key: int, pose: np.ndarray) -> None:
    import gtsam

    graph.add(gtsam.PriorFactorPose3(key, gtsam.Pose3(pose), gtsam.noiseModel.Diagonal.Sigmas(np.full(6, 1e-6))))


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

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    _anchor(graph, 0, odometry_poses[0])
    _add_chain(graph, values, 0, odometry_poses, odometry_poses, config, odometry_shapes)
    for edge in loops:
        if edge.accepted:
            noise = _loop_noise(edge, config, verification, robust)
            graph.add(gtsam.BetweenFactorPose3(edge.match_id, edge.query_id, gtsam.Pose3(edge.transform), noise))
    return graph, values


def _solve(graph, values, known_inliers: int, loops: int, config: GraphConfig):
    """Levenberg-Marquardt, or GNC over the loop factors (the factors after the first
    ``known_inliers``); returns the optimized values, each loop's weight and the iterations."""
    import gtsam

    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(config.max_iterations)
    if config.robust_kernel == "gnc":
        # Graduated non-convexity: starts convex and tightens towards truncated least squares,
        # so a large but true drift correction is not mistaken for an outlier the way a fixed
        # Cauchy/Huber width mistakes it; prior and odometry factors are known inliers.
        params = gtsam.GncLMParams(lm)
        params.setLossType(gtsam.GncLossType.TLS)
        params.setKnownInliers(list(range(known_inliers)))
        optimizer = gtsam.GncLMOptimizer(graph, values, params)
        result = optimizer.optimize()
        return result, [float(w) for w in np.asarray(optimizer.getWeights())[known_inliers:]], -1
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, lm)
    result = optimizer.optimize()
    return result, [1.0] * loops, optimizer.iterations()


def optimize(
    odometry_poses: np.ndarray,
    loops: Sequence[LoopEdge],
    config: GraphConfig,
    verification: VerificationConfig,
    odometry_shapes: Sequence[np.ndarray | None] | None = None,
) -> GraphResult:
    """Optimized keyframe poses; without accepted loops the odometry comes back unchanged."""
    graph, values = build_graph(
        odometry_poses, loops, config, verification, odometry_shapes=odometry_shapes
    )
    initial_error = graph.error(values)
    accepted = sum(1 for edge in loops if edge.accepted)
    if not accepted:
        return GraphResult(np.array(odometry_poses, copy=True), initial_error, initial_error, 0)
    # The prior and the odometry factors come first: known inliers.
    result, weights, iterations = _solve(graph, values, len(odometry_poses), accepted, config)
    poses = np.stack([result.atPose3(i).matrix() for i in range(len(odometry_poses))])
    return GraphResult(poses, initial_error, graph.error(result), iterations, weights)


# -- several sessions ---------------------------------------------------------------------------

@dataclass
class SessionChain:
    """One session's keyframes in a multi-session graph.

    ``odometry_poses`` (its own odometry frame) give the chain's between factors, exactly as a
    single-session build's; ``initial_poses`` are the starting values in the joint frame
    (default: the odometry poses).
    """

    odometry_poses: np.ndarray
    initial_poses: np.ndarray | None = None
    odometry_shapes: Sequence[np.ndarray | None] | None = None

    def __len__(self) -> int:
        return len(self.odometry_poses)


@dataclass
class SessionLoop:
    """A loop factor between keyframe ``edge.match_id`` of session ``match_session`` and
    ``edge.query_id`` of ``query_session`` (rows within each session; the two may be one)."""

    match_session: int
    query_session: int
    edge: LoopEdge


@dataclass
class MultiSessionResult:
    poses: list[np.ndarray]  # per session (K_s,4,4), in the frame of its component's anchor
    components: list[list[int]]  # sessions joined by loops, ascending; the first one anchored
    initial_error: float
    final_error: float
    iterations: int
    loop_weights: list[float] = field(default_factory=list)  # per accepted loop, in order; GNC: 0 = rejected


def session_components(sessions: int, pairs: Sequence[tuple[int, int]]) -> list[list[int]]:
    """Connected components of sessions ``0..sessions-1`` joined by ``pairs``, each ascending,
    ordered by their first session."""
    parent = list(range(sessions))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in pairs:
        ra, rb = root(a), root(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    groups: dict[int, list[int]] = {}
    for s in range(sessions):
        groups.setdefault(root(s), []).append(s)
    return sorted(groups.values(), key=lambda group: group[0])


def build_multi_session_graph(
    chains: Sequence[SessionChain],
    loops: Sequence[SessionLoop],
    config: GraphConfig,
    verification: VerificationConfig,
    robust: bool = True,
):
    """One factor graph over several sessions: session ``s``'s keyframe ``i`` is variable
    ``bases[s] + i``. Each session's chain is built as ``build_graph`` builds one; the first
    session of every connected component (sessions joined by accepted loops) holds a prior at
    its first keyframe's initial pose, so a session no loop reaches keeps its own frame and
    never pulls on the others. Returns (graph, values, bases, components, known inliers: the
    number of prior and odometry factors, which come before the loop factors)."""
    import gtsam

    accepted = [loop for loop in loops if loop.edge.accepted]
    components = session_components(len(chains), [(l.match_session, l.query_session) for l in accepted])
    anchors = {component[0] for component in components}
    bases = np.concatenate([[0], np.cumsum([len(chain) for chain in chains])]).astype(int)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    known = 0
    for s, chain in enumerate(chains):
        initial = chain.odometry_poses if chain.initial_poses is None else chain.initial_poses
        if s in anchors:
            _anchor(graph, int(bases[s]), initial[0])
            known += 1
        known += _add_chain(graph, values, int(bases[s]), chain.odometry_poses, initial, config, chain.odometry_shapes)
    for loop in accepted:
        edge = loop.edge
        graph.add(gtsam.BetweenFactorPose3(
            int(bases[loop.match_session] + edge.match_id), int(bases[loop.query_session] + edge.query_id),
            gtsam.Pose3(edge.transform), _loop_noise(edge, config, verification, robust),
        ))
    return graph, values, bases, components, known


def optimize_sessions(
    chains: Sequence[SessionChain],
    loops: Sequence[SessionLoop],
    config: GraphConfig,
    verification: VerificationConfig,
) -> MultiSessionResult:
    """One optimization of several sessions (``build_multi_session_graph``), loops weighed
    as in ``optimize``; without accepted loops the initial poses come back unchanged."""
    graph, values, bases, components, known = build_multi_session_graph(chains, loops, config, verification)
    initial_error = graph.error(values)
    accepted = sum(1 for loop in loops if loop.edge.accepted)
    if not accepted:
        poses = [np.array(c.odometry_poses if c.initial_poses is None else c.initial_poses, copy=True) for c in chains]
        return MultiSessionResult(poses, components, initial_error, initial_error, 0)
    result, weights, iterations = _solve(graph, values, known, accepted, config)
    poses = [
        np.stack([result.atPose3(int(bases[s] + i)).matrix() for i in range(len(chain))])
        for s, chain in enumerate(chains)
    ]
    return MultiSessionResult(poses, components, initial_error, graph.error(result), iterations, weights)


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
