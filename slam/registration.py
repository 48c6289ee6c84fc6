"""Place-to-place registration with Open3D: the geometric check of every loop candidate."""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from slam.config import VerificationConfig
from slam.geometry import crop_range


@dataclass
class Alignment:
    """Result of aligning a source cloud onto a target cloud.

    ``transform`` maps source points into the target frame; ``information`` is the 6x6
    point-to-plane Hessian of the alignment at ``transform`` (``plane_information``), in GTSAM's
    Pose3 tangent (rotation first, then translation, perturbing ``transform`` on the right,
    i.e. in the source frame) and normalised per correspondence. Its translation block has
    trace 1: a direction no surface normal points along (a corridor's axis, a row of identical
    trees seen from the aisle) gets an eigenvalue near 0, however good the fit. ``fitness`` is
    the share of source points with a target point within the inlier distance and ``rmse``
    their RMS distance.
    """

    transform: np.ndarray
    fitness: float
    rmse: float
    correspondences: int
    information: np.ndarray


@contextmanager
def serial_open3d() -> Iterator[None]:
    """Run Open3D on one thread inside, and restore its limit after.

    Open3D's ICP and ``evaluate_registration`` sum their residuals and Hessians with TBB's
    parallel reduce, whose split and join order follow the load: on several threads the same
    clouds align to transforms that differ in the last bits from run to run, and a loop's
    gates or the graph then make the outputs differ. Alone, a reduction has one order. The
    per-point steps (normals, voxels, KD-tree) give the same result on any number of
    threads and keep them."""
    import open3d as o3d

    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(previous)


def _search(config: VerificationConfig):
    import open3d as o3d

    return o3d.geometry.KDTreeSearchParamHybrid(radius=3 * float(config.voxel_size), max_nn=20)


def prepare_cloud(points: np.ndarray, config: VerificationConfig):
    """An Open3D cloud for ``align_clouds``: cropped to ``max_range`` and voxelized.

    The surface estimates a method needs (normals of the target for point-to-plane,
    covariances of both for GICP) are added by ``align_clouds`` the first time a cloud is
    used in that role, and kept: a loop query is only ever a source, and its normals
    would be most of its preparation (orchard-summer: 117 of 156 clouds).
    Callers that align one cloud many times (relocalization) prepare it once."""
    import open3d as o3d

    cropped = crop_range(points, config.max_range)[0]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(cropped, dtype=np.float64)))
    return cloud.voxel_down_sample(float(config.voxel_size))


def ensure_normals(cloud, config: VerificationConfig):
    """The cloud, with normals estimated once at the verification scale."""
    if not cloud.has_normals():
        cloud.estimate_normals(_search(config))
    return cloud


def _ready_for_alignment(src, tgt, config: VerificationConfig) -> None:
    if config.method == "gicp":
        for cloud in (src, tgt):
            if not cloud.has_covariances():
                cloud.estimate_covariances(_search(config))
    # The target's normals give the alignment's information (``plane_information``) whatever
    # the method.
    ensure_normals(tgt, config)


def align_places(
    source: np.ndarray, target: np.ndarray, initial: np.ndarray, config: VerificationConfig
) -> Alignment:
    """Coarse-to-fine ICP of ``source`` onto ``target`` from ``initial`` (source -> target)."""
    return align_clouds(prepare_cloud(source, config), prepare_cloud(target, config), initial, config)


def align_clouds(
    src, tgt, initial: np.ndarray, config: VerificationConfig,
    enough_after_first_stage: Callable[[np.ndarray, np.ndarray], bool] | None = None,
) -> Alignment:
    """``align_places`` on clouds made by ``prepare_cloud``.

    ``enough_after_first_stage(start, transform)``: when it holds for the first stage's start
    and result, the finer stages are skipped and that result is scored (at the inlier
    distance). The finer stages refine by centimetres what the coarse one settled: a
    decision the coarse result already makes needs no more (``too_far_apart``)."""
    import open3d as o3d

    _ready_for_alignment(src, tgt, config)
    reg = o3d.pipelines.registration
    if config.method == "gicp":
        estimation = reg.TransformationEstimationForGeneralizedICP()
        register = reg.registration_generalized_icp
    else:
        estimation = reg.TransformationEstimationPointToPlane()
        register = reg.registration_icp
    transform = np.asarray(initial, dtype=np.float64)
    distance = float(config.max_correspondence)
    # Halve the correspondence distance until it reaches the inlier distance: wide enough
    # first to pull in a revisit a few metres off, tight at the end to measure it.
    first_stage, scored = True, False  # scored: the last stage ran at the inlier distance
    while True:
        with serial_open3d():
            result = register(
                src, tgt, distance, transform, estimation,
                reg.ICPConvergenceCriteria(
                    relative_fitness=config.convergence, relative_rmse=config.convergence, max_iteration=20,
                ),
            )
        start, transform = transform, np.asarray(result.transformation)
        if distance <= config.inlier_distance:
            scored = distance == config.inlier_distance
            break
        if first_stage and enough_after_first_stage is not None and enough_after_first_stage(start, transform):
            break
        first_stage = False
        distance = max(distance / 2.0, float(config.inlier_distance))
    if not scored:  # a first stage tighter than the inlier distance, or given up after it
        with serial_open3d():
            result = reg.evaluate_registration(src, tgt, float(config.inlier_distance), transform)
    # The last stage ran at the inlier distance and Open3D scores its result at its final
    # transform: its fitness, RMSE and correspondences are those of evaluating it again (to
    # the last bit, tested).
    pairs = np.asarray(result.correspondence_set)
    information = plane_information(
        np.asarray(src.points)[pairs[:, 0]], np.asarray(tgt.normals)[pairs[:, 1]], transform
    ) / max(len(pairs), 1)
    return Alignment(
        transform=transform,
        fitness=float(result.fitness),
        rmse=float(result.inlier_rmse),
        correspondences=len(pairs),
        information=information,
    )


def too_far_apart(beyond: float, margin: float) -> Callable[[np.ndarray, np.ndarray], bool]:
    """For ``align_clouds``: a first stage that ends with the two frames more than ``beyond``
    apart, within ``margin`` of where it started, has confirmed what the initial guess said:
    the places are too far apart for a loop (the neighbouring orchard aisle)."""

    def confirmed(start: np.ndarray, transform: np.ndarray) -> bool:
        return bool(
            np.linalg.norm(transform[:3, 3]) > beyond
            and np.linalg.norm((np.linalg.inv(start) @ transform)[:3, 3]) < margin
        )

    return confirmed


def plane_information(sources: np.ndarray, target_normals: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """(6,6) sum of JᵀJ over matched pairs, J the derivative of the point-to-plane residual
    ``n · (T s - t)`` with respect to a right perturbation ``T Exp(ω, v)`` of ``transform``:
    J = [s × n', n'] with n' = Rᵀn the target normal in the source frame (rotation then
    translation, GTSAM's Pose3 tangent, as a BetweenFactor's noise model is expressed).

    Unlike point-to-point information (identity per pair in translation), it is as weak as the
    geometry along directions that no surface faces: sliding along a wall or a hedge changes
    no residual."""
    if len(sources) == 0:
        return np.zeros((6, 6))
    normals = np.asarray(target_normals, dtype=np.float64) @ np.asarray(transform)[:3, :3]
    jacobian = np.hstack([np.cross(np.asarray(sources, dtype=np.float64), normals), normals])
    return jacobian.T @ jacobian


def measurement_information(alignment: Alignment, config: VerificationConfig) -> np.ndarray:
    """(6,6) the information of an alignment as a measurement of its relative pose (GTSAM
    Pose3 tangent, right perturbation): the per-pair Hessian scaled by the residual and by
    ``effective_points`` independent pairs. Correspondences are far from independent
    (neighbouring points see the same surface), so their count is not used; the geometry
    still shapes it: weakly constrained directions get small eigenvalues."""
    sigma = max(alignment.rmse, 0.05) if np.isfinite(alignment.rmse) else 0.1
    information = alignment.information * config.effective_points / sigma**2
    return 0.5 * (information + information.T) + np.eye(6) * 1e-6


def restart_offsets(alignment: Alignment, distances: tuple[float, ...]) -> list[np.ndarray]:
    """(4,4) right perturbations of ``alignment.transform`` from which to align again: every
    ``distances`` step along both horizontal principal directions of the translation
    information, both ways. Along the weak direction (a row, a corridor) a repeated structure
    offers its aliases; along the strong one the neighbouring row."""
    block = alignment.information[3:5, 3:5]
    _, vectors = np.linalg.eigh(0.5 * (block + block.T))
    offsets = []
    for direction in vectors.T:
        for distance in distances:
            for sign in (1.0, -1.0):
                offset = np.eye(4)
                offset[:2, 3] = sign * distance * direction
                offsets.append(offset)
    return offsets


def competing_fit(
    src, tgt, alignment: Alignment, config: VerificationConfig,
    admissible: Callable[[np.ndarray], bool] | None = None,
) -> str | None:
    """Why ``alignment`` is ambiguous, or None: ICP run again from ``restart_offsets`` of it
    must come back to the same measurement (within the inlier distance of every source point,
    or within ``ambiguity_chi2`` in the measurement's own information, which lets a restart
    wander along a direction the geometry does not constrain), or end at a fit clearly worse
    than it, or at a pose the caller's gates would refuse anyway (``admissible``: the places
    too far apart, odometry disagreeing). A restart that lands on a distinct admissible pose
    fitting as well means the places match in more than one way (a row of like trees, a
    corridor's repeated doors): the measurement is then whichever alias ICP found first, and
    no gate on its fitness can tell which.

    The two fits are compared on the points that witness their difference, those whose
    surface normal faces the way the pose change moves them (a trunk's side for a shift
    along the row; not the ground): ``witness_fitness``. As well means within two standard
    errors of a share measured on ``effective_points`` independent points, at its largest.
    A restart whose first ICP stage already settles it (back at the accepted fit, or
    inadmissible) skips the finer stages, which move it by centimetres."""
    distances = tuple(config.ambiguity_distances or ())
    if not distances:
        return None
    from scipy.spatial import cKDTree

    ensure_normals(src, config)
    points, normals = np.asarray(src.points), np.asarray(src.normals)

    def same_fit(transform: np.ndarray) -> bool:
        moved = points @ (transform[:3, :3] - alignment.transform[:3, :3]).T + (
            transform[:3, 3] - alignment.transform[:3, 3]
        )
        return float(np.sqrt(np.mean(np.sum(moved**2, axis=1)))) < config.inlier_distance

    def settled(transform: np.ndarray) -> bool:
        return same_fit(transform) or (admissible is not None and not admissible(transform))

    information = measurement_information(alignment, config)
    targets = None
    margin = 2.0 * 0.5 / float(np.sqrt(config.effective_points))
    for offset in restart_offsets(alignment, distances):
        restart = align_clouds(
            src, tgt, alignment.transform @ offset, config, lambda _, transform: settled(transform)
        )
        if settled(restart.transform):
            continue
        delta = tangent_offset(alignment.transform, restart.transform)
        if float(delta @ information @ delta) <= config.ambiguity_chi2:
            continue  # elsewhere only along what the geometry leaves free
        if targets is None:
            targets = cKDTree(np.asarray(tgt.points))
        ours, theirs = witness_fitness(points, normals, targets, alignment.transform, restart.transform, config)
        if theirs >= ours - margin:
            shift = float(np.linalg.norm(delta[3:]))
            return f"ambiguous: a fit {shift:.2f} m away scores {theirs:.2f} against {ours:.2f}"
    return None


def witness_fitness(
    points: np.ndarray, normals: np.ndarray, targets, first: np.ndarray, second: np.ndarray,
    config: VerificationConfig,
) -> tuple[float, float]:
    """The inlier shares of poses ``first`` and ``second`` (source -> target) over the source
    points that can tell them apart: those moved by more than the inlier distance whose normal
    (source frame) faces the move (|cos| >= 0.5). ``targets``: a KD-tree of the target points."""
    moved = points @ (second[:3, :3] - first[:3, :3]).T + (second[:3, 3] - first[:3, 3])
    length = np.linalg.norm(moved, axis=1)
    facing = np.abs(np.sum((normals @ first[:3, :3].T) * moved, axis=1)) >= 0.5 * length
    witnesses = points[facing & (length > config.inlier_distance)]
    if len(witnesses) == 0:
        return 0.0, 0.0
    shares = []
    for pose in (first, second):
        distance, _ = targets.query(witnesses @ pose[:3, :3].T + pose[:3, 3], distance_upper_bound=config.inlier_distance)
        shares.append(float(np.mean(np.isfinite(distance))))
    return shares[0], shares[1]


def tangent_offset(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(6,) the right-perturbation ``(ω, v)`` that takes pose ``a`` to pose ``b``
    (``b = a Exp(ω, v)``, first order in the translation): the difference two estimates of
    one relative pose make in an ``Alignment.information`` metric."""
    from slam.geometry import rotation_vector

    delta = np.linalg.inv(a) @ b
    return np.concatenate([rotation_vector(delta[:3, :3]), delta[:3, 3]])
