"""Place-to-place registration with Open3D: the geometric check of every loop candidate."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam.config import VerificationConfig
from slam.geometry import crop_range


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


def _cloud(points: np.ndarray, voxel: float, normal_radius: float, with_covariances: bool):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    cloud = cloud.voxel_down_sample(voxel)
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=20)
    cloud.estimate_normals(search)
    if with_covariances:
        cloud.estimate_covariances(search)
    return cloud


def prepare_cloud(points: np.ndarray, config: VerificationConfig):
    """An Open3D cloud ready for ``align_clouds``: cropped to ``max_range``, voxelized, with
    normals (and covariances for GICP). Preparing is most of an alignment's cost, so callers
    that align one cloud many times (relocalization) prepare it once."""
    voxel = float(config.voxel_size)
    return _cloud(crop_range(points, config.max_range)[0], voxel, 3 * voxel, config.method == "gicp")


def align_places(
    source: np.ndarray, target: np.ndarray, initial: np.ndarray, config: VerificationConfig
) -> Alignment:
    """Coarse-to-fine ICP of ``source`` onto ``target`` from ``initial`` (source -> target)."""
    return align_clouds(prepare_cloud(source, config), prepare_cloud(target, config), initial, config)


def align_clouds(src, tgt, initial: np.ndarray, config: VerificationConfig) -> Alignment:
    """``align_places`` on clouds made by ``prepare_cloud``."""
    import open3d as o3d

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
    while True:
        result = register(
            src, tgt, distance, transform, estimation,
            reg.ICPConvergenceCriteria(
                relative_fitness=config.convergence, relative_rmse=config.convergence, max_iteration=20,
            ),
        )
        transform = np.asarray(result.transformation)
        if distance <= config.inlier_distance:
            break
        distance = max(distance / 2.0, float(config.inlier_distance))
    evaluation = reg.evaluate_registration(src, tgt, float(config.inlier_distance), transform)
    correspondences = len(evaluation.correspondence_set)
    information = np.asarray(
        reg.get_information_matrix_from_point_clouds(src, tgt, float(config.inlier_distance), transform)
    )
    information = information / max(correspondences, 1)
    return Alignment(
        transform=transform,
        fitness=float(evaluation.fitness),
        rmse=float(evaluation.inlier_rmse),
        correspondences=correspondences,
        information=information,
    )
