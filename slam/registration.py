"""Place-to-place registration with Open3D: the geometric check of every loop candidate."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam.config import VerificationConfig
from slam.geometry import crop_range, skew_matrix


@dataclass
class Alignment:
    """Result of aligning a source cloud onto a target cloud.

    ``transform`` maps source points into the target frame; ``information`` is the 6x6
    Open3D information matrix (rotation first, then translation: GTSAM's Pose3 order)
    normalised per correspondence; ``fitness`` is the share of source points with a target
    point within the inlier distance and ``rmse`` their RMS distance.
    """

    transform: np.ndarray
    fitness: float
    rmse: float
    correspondences: int
    information: np.ndarray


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
    else:
        ensure_normals(tgt, config)


def align_places(
    source: np.ndarray, target: np.ndarray, initial: np.ndarray, config: VerificationConfig
) -> Alignment:
    """Coarse-to-fine ICP of ``source`` onto ``target`` from ``initial`` (source -> target)."""
    return align_clouds(prepare_cloud(source, config), prepare_cloud(target, config), initial, config)


def align_clouds(
    src, tgt, initial: np.ndarray, config: VerificationConfig, give_up_beyond: float | None = None,
) -> Alignment:
    """``align_places`` on clouds made by ``prepare_cloud``.

    ``give_up_beyond`` (m): when the first stage ends with the two frames further apart than
    this, within ``config.separation_margin`` of where it started, the finer stages are
    skipped and that result is scored. The coarse stage has then confirmed what the initial
    guess said, that the places are too far apart for a loop; the finer stages refine by
    centimetres (docs/benchmarks.md)."""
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
        if first_stage and give_up_beyond is not None and (
            np.linalg.norm(transform[:3, 3]) > give_up_beyond
            and np.linalg.norm((np.linalg.inv(start) @ transform)[:3, 3]) < config.separation_margin
        ):
            break
        first_stage = False
        distance = max(distance / 2.0, float(config.inlier_distance))
    if not scored:  # a first stage tighter than the inlier distance, or given up after it
        result = reg.evaluate_registration(src, tgt, float(config.inlier_distance), transform)
    # The last stage ran at the inlier distance and Open3D scores its result at its final
    # transform: its fitness, RMSE and correspondences are those of evaluating it again (to
    # the last bit, tested), which with the information matrix cost two more KD-trees of the
    # target per candidate.
    pairs = np.asarray(result.correspondence_set)
    information = point_information(np.asarray(tgt.points)[pairs[:, 1]]) / max(len(pairs), 1)
    return Alignment(
        transform=transform,
        fitness=float(result.fitness),
        rmse=float(result.inlier_rmse),
        correspondences=len(pairs),
        information=information,
    )


def point_information(targets: np.ndarray) -> np.ndarray:
    """(6,6) sum of GᵀG over the matched target points t, G = [-[t]x | I] (rotation then
    translation): Open3D's ``get_information_matrix_from_point_clouds``, in closed form from
    the points' count, sum and second moments."""
    sums = targets.sum(axis=0)
    information = np.zeros((6, 6))
    information[:3, :3] = np.eye(3) * float(np.einsum("ij,ij->", targets, targets)) - targets.T @ targets
    information[:3, 3:] = skew_matrix(sums)
    information[3:, :3] = information[:3, 3:].T
    information[3:, 3:] = np.eye(3) * len(targets)
    return information
