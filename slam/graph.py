"""The pose graph (GTSAM): odometry between-factors, robust loop factors, Levenberg-Marquardt
or graduated non-convexity; of one session (`optimize`) or several (`optimize_sessions`).

A single session's graph may also hold position priors (GNSS fixes, ``PositionPrior``) in an
outside frame (local ENU), the map -> ENU transform coming out with the poses, and floor
factors (``FloorPlane``): what each keyframe sees of a ground-plane landmark (one flat floor,
or the patches of a sloping ground) shared by the keyframes that see it."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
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
    map_to_prior: np.ndarray | None = None  # (4,4) map -> position-prior frame, with position priors
    floor_rejected: list[int] = field(default_factory=list)  # rows of the floor factors dropped as out of line


@dataclass
class PositionPrior:
    """A measured position (``position``, prior frame, e.g. a GNSS antenna in ENU) of the point
    ``point`` of keyframe ``keyframe``'s frame (the antenna where the odometry puts it at the
    fix's stamp), with its 3x3 ``covariance``."""

    keyframe: int
    point: np.ndarray
    position: np.ndarray
    covariance: np.ndarray


@dataclass
class PositionPriors:
    """Position priors and how they are weighed: ``map_to_prior`` is the initial map -> prior
    frame transform, ``kernel`` "huber", "cauchy" or "none"."""

    priors: Sequence[PositionPrior]
    map_to_prior: np.ndarray
    kernel: str = "huber"
    kernel_width: float = 1.345


@dataclass
class FloorPlane:
    """What keyframe ``keyframe`` sees of the ground plane ``landmark``: the plane's unit normal
    (pointing up) in its frame and the sensor's height above it (m), with their std devs
    (rad, m; None: the graph config's ``floor_tilt_sigma_deg`` and ``floor_sigma``)."""

    keyframe: int
    normal: np.ndarray
    height: float
    landmark: int = 0
    sigma_tilt: float | None = None
    sigma_height: float | None = None
    normal_covariance: np.ndarray | None = None  # (3,3) of the seen normal, keyframe frame; replaces sigma_tilt
    # Near the first keyframe: where the landmark is in the map frame (``_add_floor``), with the
    # fit's own (tilt rad, height m) std devs, not inflated for the odometry's drift.
    reference: tuple[float, float] | None = None


FLOOR_CHI2 = 16.27  # chi-square, 3 degrees of freedom, p = 0.001: a floor factor out of line


def floor_key(landmark: int) -> int:
    """The graph key of ground-plane landmark ``landmark`` (keyframes are keys 0..K-1)."""
    import gtsam

    return gtsam.symbol("g", landmark)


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


def _add_priors(graph, values, keyframes: int, initial: np.ndarray, positions: PositionPriors | None,
                floor: Sequence[FloorPlane], config: GraphConfig) -> None:
    """The position priors (GPSFactorArm: the antenna ``point`` of its keyframe at
    ``position``) and the floor factors (``_add_floor``). Both are GTSAM's own factors: GNC copies every factor
    it weighs, and a Python CustomFactor cannot be copied."""
    import gtsam

    if positions is not None:
        for prior in positions.priors:
            noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(prior.covariance, dtype=np.float64))
            if positions.kernel == "cauchy":
                noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(positions.kernel_width), noise)
            elif positions.kernel == "huber":
                noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(positions.kernel_width), noise)
            graph.add(gtsam.GPSFactorArm(prior.keyframe, np.asarray(prior.position, dtype=np.float64),
                                         np.asarray(prior.point, dtype=np.float64), noise))
    if floor:
        _add_floor(graph, values, initial, floor, config)


def _seen_floor(floor: Sequence[FloorPlane]) -> list[int]:
    """Rows of ``floor`` whose landmark two keyframes or more see (one alone constrains
    nothing): the graph's floor factors, in this order."""
    counts: dict[int, int] = {}
    for entry in floor:
        counts[entry.landmark] = counts.get(entry.landmark, 0) + 1
    return [k for k, entry in enumerate(floor) if counts[entry.landmark] >= 2]


def _add_floor(graph, values, initial: np.ndarray, floor: Sequence[FloorPlane], config: GraphConfig) -> None:
    """A ground-plane landmark (gtsam.OrientedPlane3) per ``landmark`` (``_seen_floor``) and an
    OrientedPlane3Factor per keyframe that sees it: its error is the seen normal's two tangent
    angles and the height, nothing else (yaw and the position along the plane are free).

    The landmark starts at the mean of the planes its reference keyframes (or all of its
    keyframes) see, taken into the graph frame by their ``initial`` poses. With reference
    entries (none at all: the first entry is the reference) it is held there by one more
    factor, from the first keyframe (the anchor), as tight as the reference fits together
    (their ``reference`` std devs over the square root of their count): without it a landmark
    whose factors are weak is free, and the whole map may tilt with it about the anchored first
    keyframe (one odometry factor resists) to absorb the drift.

    OrientedPlane3Factor cannot be copied, and GNC copies every factor it weighs: ``optimize``
    solves a graph with floor factors by Levenberg-Marquardt (see there)."""
    import gtsam

    rows = _seen_floor(floor)
    if rows and all(floor[k].reference is None for k in rows):  # the first one seen is the reference
        first = floor[rows[0]]
        tilt = first.sigma_tilt if first.sigma_tilt is not None else np.radians(config.floor_tilt_sigma_deg)
        height = first.sigma_height if first.sigma_height is not None else config.floor_sigma
        floor = list(floor)
        floor[rows[0]] = replace(first, reference=(float(tilt), float(height)))
    seen: dict[int, list[tuple[FloorPlane, np.ndarray, float]]] = {}  # landmark: (entry, normal, offset)
    for k in rows:
        entry = floor[k]
        pose = np.asarray(initial[entry.keyframe], dtype=np.float64)
        normal = pose[:3, :3] @ _unit(entry.normal)
        seen.setdefault(entry.landmark, []).append((entry, normal, entry.height - normal @ pose[:3, 3]))
    anchor = gtsam.Pose3(np.asarray(initial[0], dtype=np.float64))
    for landmark, views in seen.items():
        held = [view for view in views if view[0].reference is not None]
        start = held or views
        normal = _unit(np.mean([n for _, n, _ in start], axis=0))
        plane = gtsam.OrientedPlane3(*normal, float(np.mean([d for _, _, d in start])))  # n . x + d = 0
        values.insert(floor_key(landmark), plane)
        if held:  # the reference plane as the anchored first keyframe sees it
            tilt = np.sqrt(np.mean([entry.reference[0] ** 2 for entry, _, _ in held]) / len(held))
            height = np.sqrt(np.mean([entry.reference[1] ** 2 for entry, _, _ in held]) / len(held))
            graph.add(gtsam.OrientedPlane3Factor(plane.transform(anchor).planeCoefficients(),
                                                 gtsam.noiseModel.Diagonal.Sigmas(np.array([tilt, tilt, height])),
                                                 0, floor_key(landmark)))
    for k in rows:
        graph.add(_floor_factor(floor[k], config))


def _floor_factor(entry: FloorPlane, config: GraphConfig):
    import gtsam

    normal = _unit(entry.normal)
    height = entry.sigma_height if entry.sigma_height is not None else config.floor_sigma
    covariance = np.zeros((3, 3))
    if entry.normal_covariance is not None:
        # GTSAM measures the tilt error along the *predicted* normal's tangent axes, which turn
        # by 90 degrees where its |n_x| and |n_y| swap (near a level floor's normal): an
        # anisotropic covariance would land on the wrong axes. Isotropic at the fit's largest
        # tangent variance holds whatever the axes.
        basis = np.asarray(gtsam.Unit3(normal).basis())  # (3,2): the measured normal's tangent axes
        covariance[:2, :2] = np.linalg.eigvalsh(basis.T @ np.asarray(entry.normal_covariance) @ basis)[-1] * np.eye(2)
    else:
        tilt = entry.sigma_tilt if entry.sigma_tilt is not None else np.radians(config.floor_tilt_sigma_deg)
        covariance[:2, :2] = tilt**2 * np.eye(2)
    covariance[2, 2] = height**2
    return gtsam.OrientedPlane3Factor(np.append(normal, entry.height), gtsam.noiseModel.Gaussian.Covariance(covariance),
                                      entry.keyframe, floor_key(entry.landmark))


def _floor_outliers(graph, result, floor: Sequence[FloorPlane], loops: int) -> list[tuple[float, int]]:
    """(chi-square, row of ``floor``) of each factor still out of line (chi-square over
    ``FLOOR_CHI2``) at the optimized values ``result``: a plane seen wrongly, or a keyframe off
    the landmark's plane (a step, a ramp), that the checks before the graph let through. The
    keyframes' floor factors are the graph's last before its ``loops`` loop factors.

    The chi-square is the factor's *studentized* residual (``studentized_chi2``): the graph
    bends towards every factor, the more so the looser the odometry around it, so a factor's
    residual in its own covariance understates what it disagrees by (a 10-sigma step left a
    chi-square of 8.5 on a straight chain: tests/test_floor.py); against the covariance the
    residual has when the factor agrees with the rest, it is what leaving the factor out would
    show, and keeps its chi-square distribution: the same threshold holds."""
    import gtsam

    rows = _seen_floor(floor)
    first = graph.size() - loops - len(rows)
    try:
        marginals = gtsam.Marginals(graph, result)
    except RuntimeError:
        # GTSAM found the linearized system indeterminant (a direction nothing holds): no
        # posterior covariance to studentize with, so the factors' own covariances judge.
        marginals = None
    chi2 = [(2.0 * graph.at(first + j).error(result) if marginals is None
             else studentized_chi2(graph.at(first + j), result, marginals), k) for j, k in enumerate(rows)]
    return [(value, k) for value, k in chi2 if value > FLOOR_CHI2]


def studentized_chi2(factor, values, marginals) -> float:
    """r^T (I - A P A^T)^-1 r for a Gaussian factor at the optimum ``values``: r its whitened
    residual, A its whitened Jacobian, P the joint posterior covariance of its variables
    (``marginals``, of the graph that holds it). I - A P A^T is the covariance of the residual
    of a factor that agrees with the rest (its redundancy, 0..1 per direction: how much of an
    error in it the rest of the graph can see); a factor that alone decides a direction (no
    redundancy there) cannot be checked in it, and that direction is left out."""
    import gtsam

    jacobian, residual = factor.linearize(values).jacobian()
    covariance = marginals.jointMarginalCovariance(gtsam.KeyVector(list(factor.keys()))).fullMatrix()
    redundancy = np.eye(len(residual)) - jacobian @ covariance @ jacobian.T
    return float(residual @ np.linalg.pinv(0.5 * (redundancy + redundancy.T), hermitian=True) @ residual)


def _unit(vector) -> np.ndarray:
    vector = np.asarray(vector, dtype=np.float64)
    return vector / np.linalg.norm(vector)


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
    positions: PositionPriors | None = None,
    floor: Sequence[FloorPlane] = (),
    initial_poses: np.ndarray | None = None,
):
    """The factor graph and initial values (keyframe ``i`` is variable ``i``; its initial
    value ``initial_poses[i]``, default the odometry).

    ``odometry_shapes[i]`` shapes the covariance of the factor from keyframe ``i - 1`` to ``i``
    (see ``odometry_covariance``). ``robust=False`` leaves the loop factors Gaussian (the g2o
    format has no robust kernels). Position priors and floor factors come after the odometry
    and before the loops: known inliers for GNC.

    With position priors the graph's frame is theirs (ENU): the keyframes start at
    ``positions.map_to_prior`` times their initial poses, and the first one holds a weak prior
    there instead of the anchor (the fixes place and orient the map; ``optimize`` takes the
    result back to the map frame, where the first keyframe is where the odometry put it).
    """
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    initial = odometry_poses if initial_poses is None else initial_poses
    if positions is not None and len(positions.priors):
        initial = np.asarray(positions.map_to_prior)[None] @ initial
        weak = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1] * 3 + [10.0] * 3))
        graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(initial[0]), weak))
    else:
        _anchor(graph, 0, odometry_poses[0])
        positions = None
    _add_chain(graph, values, 0, odometry_poses, initial, config, odometry_shapes)
    _add_priors(graph, values, len(odometry_poses), initial, positions, floor, config)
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
    if config.robust_kernel == "gnc" and loops:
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
    positions: PositionPriors | None = None,
    floor: Sequence[FloorPlane] = (),
    initial_poses: np.ndarray | None = None,
) -> GraphResult:
    """Optimized keyframe poses; without accepted loops, position priors or floor factors the
    odometry comes back unchanged. ``initial_poses``: where the optimization starts (default:
    the odometry; the map -> prior frame starts at ``positions.map_to_prior``)."""
    graph, values = build_graph(
        odometry_poses, loops, config, verification, odometry_shapes=odometry_shapes,
        positions=positions, floor=floor, initial_poses=initial_poses,
    )
    initial_error = graph.error(values)
    accepted = sum(1 for edge in loops if edge.accepted)
    with_priors = positions is not None and len(positions.priors) > 0
    if not accepted and not with_priors and len(floor) < 2:
        return GraphResult(np.array(odometry_poses, copy=True), initial_error, initial_error, 0)
    floor = list(floor)
    if len(floor) and accepted and config.robust_kernel == "gnc":
        # GNC copies every factor it weighs and OrientedPlane3Factor has no copy: GNC weighs
        # the loops without the floor, then Levenberg-Marquardt solves with the loops it kept.
        plain, plain_values = build_graph(
            odometry_poses, loops, config, verification, odometry_shapes=odometry_shapes,
            positions=positions, initial_poses=initial_poses,
        )
        _, weights, _ = _solve(plain, plain_values, plain.size() - accepted, accepted, config)
        kept = iter(weights)
        loops = [edge for edge in loops if edge.accepted and next(kept) > 0.5]
        return _optimize_floor(odometry_poses, loops, config, verification, odometry_shapes, positions, floor,
                               initial_poses, initial_error, weights)
    if len(floor):
        return _optimize_floor(odometry_poses, loops, config, verification, odometry_shapes, positions, floor,
                               initial_poses, initial_error, None)
    # The prior, the odometry, position and floor factors come first: known inliers.
    result, weights, iterations = _solve(graph, values, graph.size() - accepted, accepted, config)
    return _result(result, odometry_poses, with_priors, initial_error, graph.error(result), iterations, weights, [])


def _optimize_floor(odometry_poses, loops, config: GraphConfig, verification, odometry_shapes, positions, floor,
                    initial_poses, initial_error: float, weights: list[float] | None) -> GraphResult:
    """``optimize`` with floor factors, by Levenberg-Marquardt (loops under the configured
    Cauchy/Huber kernel, or the ones GNC kept: ``weights``): solved; while a floor factor is
    out of line (``_floor_outliers``), the worst one is dropped and the graph solved again from
    the same start. One at a time: a gross outlier pulls its neighbours' keyframes off the
    floor with it, and their factors, out of line only because of it, agree again once it is
    gone (dropping all of them at once lost them too). Nothing out of line: one solve."""
    accepted = sum(1 for edge in loops if edge.accepted)
    lm = config.model_copy(update={"robust_kernel": "none"}) if config.robust_kernel == "gnc" else config
    rejected: set[int] = set()  # rows of ``floor`` dropped
    while True:
        rows = [k for k in range(len(floor)) if k not in rejected]
        kept = [floor[k] for k in rows]
        graph, values = build_graph(
            odometry_poses, loops, lm, verification, odometry_shapes=odometry_shapes,
            positions=positions, floor=kept, initial_poses=initial_poses,
        )
        result, loop_weights, iterations = _solve(graph, values, graph.size() - accepted, accepted, lm)
        outliers = _floor_outliers(graph, result, kept, accepted)
        if not outliers:
            break
        rejected.add(rows[max(outliers)[1]])
    with_priors = positions is not None and len(positions.priors) > 0
    return _result(result, odometry_poses, with_priors, initial_error, graph.error(result), iterations,
                   weights if weights is not None else loop_weights, sorted(rejected))


def _result(result, odometry_poses: np.ndarray, with_priors: bool, initial_error: float, final_error: float,
            iterations: int, weights: list[float], rejected: list[int]) -> GraphResult:
    poses = np.stack([result.atPose3(i).matrix() for i in range(len(odometry_poses))])
    alignment = None
    if with_priors:  # back from the priors' frame: the first keyframe defines the map frame
        alignment = poses[0] @ np.linalg.inv(odometry_poses[0])
        poses = np.linalg.inv(alignment)[None] @ poses
    return GraphResult(poses, initial_error, final_error, iterations, weights, alignment, rejected)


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
