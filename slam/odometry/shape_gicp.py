"""GICP to the nearest voxel mean of the local map, with covariances that keep the shape of
each neighbourhood (``odometry.gicp.correspondences: nearest``).

GICP models every point as a Gaussian of its neighbourhood. small_gicp (as most GICP
implementations) turns every neighbourhood into a plane: eigenvalues (1e-3, 1, 1) in its
eigenbasis. That is right for surfaces, and for surfaces sampled as lines (one ring of a
sparse LiDAR on the ground): the missing direction lies in the surface. It is wrong for
volumetric scatter (canopy, grass, shrubs): each scatter neighbourhood becomes a plane of
arbitrary normal that the next scan samples differently, and hundreds of those pull the fit
more than the few trunks that hold the position (tests/test_shape_gicp.py; docs/odometry.md).

So each neighbourhood is labelled by its dimensionality (the largest of the linear, planar
and scatter shares of its standard deviations, Demantke et al. 2011; no threshold): lines
and planes get the plane model, scatter keeps its own covariance (no eigenvalue below the
plane model's 1e-3 m^2), which weighs it as what it is: a blob that holds the position
loosely in every direction.

Everything is numpy and scipy's KD-tree, on one thread (on several, scipy starts threads per
query, which costs more than the searches of a few thousand points); sums run in a fixed order, so
the pose does not depend on the thread count.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from slam.geometry import rotation_matrix

# The plane model's eigenvalues (m^2): a surface ~3 cm thick, metres wide (small_gicp's).
PLANE_EIGENVALUES = np.array([1e-3, 1.0, 1.0])
NEIGHBOURS = 10


def neighbourhood_covariances(points: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """(M,3,3) the covariance of each row of ``neighbours`` (M,k indices into ``points``)."""
    group = points[neighbours]
    centred = group - group.mean(axis=1, keepdims=True)
    return (centred.transpose(0, 2, 1) @ centred) / (neighbours.shape[1] - 1)


def symmetric_eigenvalues(matrices: np.ndarray) -> np.ndarray:
    """(M,3) ascending eigenvalues of symmetric 3x3 matrices, in closed form (the
    trigonometric solution of the characteristic cubic; several times faster than
    ``np.linalg.eigh`` on many small matrices)."""
    trace_third = np.trace(matrices, axis1=1, axis2=2) / 3.0
    off = matrices[:, 0, 1] ** 2 + matrices[:, 0, 2] ** 2 + matrices[:, 1, 2] ** 2
    diagonal = np.diagonal(matrices, axis1=1, axis2=2) - trace_third[:, None]
    scale = np.sqrt(((diagonal**2).sum(axis=1) + 2.0 * off) / 6.0)
    shifted = matrices - trace_third[:, None, None] * np.eye(3)
    safe = np.where(scale > 0, scale, 1.0)
    half_determinant = np.linalg.det(shifted / safe[:, None, None]) / 2.0
    angle = np.arccos(np.clip(half_determinant, -1.0, 1.0)) / 3.0
    largest = trace_third + 2.0 * scale * np.cos(angle)
    smallest = trace_third + 2.0 * scale * np.cos(angle + 2.0 * np.pi / 3.0)
    return np.stack([smallest, 3.0 * trace_third - largest - smallest, largest], axis=1)


def least_eigenvectors(matrices: np.ndarray, smallest: np.ndarray) -> np.ndarray:
    """(M,3) unit eigenvectors of ``smallest`` (each matrix's least eigenvalue): the largest
    cross product of two rows of ``matrix - smallest I``, which span the other two
    eigenvectors. Where no cross product stands out of rounding (two equal least
    eigenvalues: a line, any vector across it will do), ``np.linalg.eigh`` decides."""
    rows = matrices - smallest[:, None, None] * np.eye(3)
    crosses = np.stack([
        np.cross(rows[:, 0], rows[:, 1]), np.cross(rows[:, 0], rows[:, 2]), np.cross(rows[:, 1], rows[:, 2]),
    ], axis=1)
    lengths = np.linalg.norm(crosses, axis=2)
    best = lengths.argmax(axis=1)
    picked = np.arange(len(matrices))
    vectors = crosses[picked, best]
    length = lengths[picked, best]
    scale = np.abs(matrices).max(axis=(1, 2))
    unclear = length <= 1e-9 * scale**2
    if unclear.any():
        vectors[unclear] = np.linalg.eigh(matrices[unclear])[1][:, :, 0]
        length[unclear] = 1.0
    return vectors / length[:, None]


def shape_covariances(covariances: np.ndarray) -> np.ndarray:
    """(M,3,3) the registration model of each neighbourhood covariance: lines and planes as
    the plane model about their least-spread direction, scatter as it is, floored at the
    plane's thickness."""
    eigenvalues = symmetric_eigenvalues(covariances)
    sigma = np.sqrt(np.maximum(eigenvalues, 0.0))
    linear, planar, scatter = sigma[:, 2] - sigma[:, 1], sigma[:, 1] - sigma[:, 0], sigma[:, 0]
    is_scatter = (scatter > linear) & (scatter > planar)
    surface = ~is_scatter
    models = covariances.copy()
    # The plane model, diag(1e-3, 1, 1) in the eigenbasis: I - (1 - 1e-3) n n^T.
    normals = least_eigenvectors(covariances[surface], eigenvalues[surface, 0])
    models[surface] = np.eye(3) - (PLANE_EIGENVALUES[2] - PLANE_EIGENVALUES[0]) * (
        normals[:, :, None] * normals[:, None, :]
    )
    thin = is_scatter & (eigenvalues[:, 0] < PLANE_EIGENVALUES[0])
    if thin.any():  # rare: a blob only centimetres across
        values, vectors = np.linalg.eigh(covariances[thin])
        models[thin] = (vectors * np.maximum(values, PLANE_EIGENVALUES[0])[:, None, :]) @ vectors.transpose(0, 2, 1)
    return models


Model = Callable[[np.ndarray], np.ndarray]  # neighbourhood covariances -> registration covariances


def _model_of_neighbourhoods(points: np.ndarray, tree, queries: np.ndarray, model: Model) -> np.ndarray:
    """(M,3,3) ``model`` of the neighbourhood (the ``NEIGHBOURS`` nearest of ``points`` in
    ``tree``, a cKDTree of them) of each query. A cloud of fewer than three points has no
    shape: identity (what small_gicp gives a point without enough neighbours)."""
    count = min(NEIGHBOURS, len(points))
    if count < 3:
        return np.broadcast_to(np.eye(3), (len(queries), 3, 3)).copy()
    _, neighbours = tree.query(queries, count)
    return model(neighbourhood_covariances(points, neighbours))


def cloud_covariances(points: np.ndarray, model: Model = shape_covariances) -> np.ndarray:
    """(N,3,3) the registration model of every point's neighbourhood in its own cloud."""
    from scipy.spatial import cKDTree

    return _model_of_neighbourhoods(points, cKDTree(points), points, model)


class NearestMeanTarget:
    """The local map's voxel means as a registration target: a KD-tree, and each mean's
    covariance made when a correspondence first needs it (a scan touches a fraction of the
    map)."""

    def __init__(self, means: np.ndarray, model: Model = shape_covariances) -> None:
        from scipy.spatial import cKDTree

        self.means = np.ascontiguousarray(means, dtype=np.float64)
        self.model = model
        self.tree = cKDTree(self.means)
        self._covariances = np.zeros((len(self.means), 3, 3))
        self._known = np.zeros(len(self.means), dtype=bool)

    def covariances(self, indices: np.ndarray) -> np.ndarray:
        missing = np.unique(indices[~self._known[indices]])
        if len(missing):
            self._covariances[missing] = _model_of_neighbourhoods(
                self.means, self.tree, self.means[missing], self.model
            )
            self._known[missing] = True
        return self._covariances[indices]


def symmetric_inverse(matrices: np.ndarray) -> np.ndarray:
    """(M,3,3) inverses of symmetric positive definite 3x3 matrices by their adjugates
    (several times faster than ``np.linalg.inv`` on many small matrices)."""
    a, b, c = matrices[:, 0, 0], matrices[:, 0, 1], matrices[:, 0, 2]
    d, e, f = matrices[:, 1, 1], matrices[:, 1, 2], matrices[:, 2, 2]
    adjugate = np.empty_like(matrices)
    adjugate[:, 0, 0] = d * f - e * e
    adjugate[:, 0, 1] = adjugate[:, 1, 0] = c * e - b * f
    adjugate[:, 0, 2] = adjugate[:, 2, 0] = b * e - c * d
    adjugate[:, 1, 1] = a * f - c * c
    adjugate[:, 1, 2] = adjugate[:, 2, 1] = b * c - a * e
    adjugate[:, 2, 2] = a * d - b * b
    determinant = a * adjugate[:, 0, 0] + b * adjugate[:, 0, 1] + c * adjugate[:, 0, 2]
    return adjugate / determinant[:, None, None]


@dataclass
class Registration:
    """small_gicp's result fields that odometry reads."""

    T_target_source: np.ndarray
    H: np.ndarray  # 6x6 Gauss-Newton Hessian at the last linearization (rotation, translation; source frame)
    num_inliers: int


def align(
    target: NearestMeanTarget, source: np.ndarray, source_covariances: np.ndarray, initial: np.ndarray,
    max_correspondence_distance: float, max_iterations: int,
) -> Registration:
    """Gauss-Newton GICP of ``source`` (N,3) onto ``target`` from ``initial``: each source
    point matched to its nearest mean within the distance, the pose perturbed on the right
    (in the source frame, as small_gicp and GTSAM do). Ends when an update is below 0.1 deg
    and 1 mm (small_gicp's defaults) or after ``max_iterations``."""
    transform = np.array(initial, dtype=np.float64)
    hessian = np.zeros((6, 6))
    inliers = 0
    skew_source = np.zeros((len(source), 3, 3))
    skew_source[:, 0, 1], skew_source[:, 0, 2] = -source[:, 2], source[:, 1]
    skew_source[:, 1, 0], skew_source[:, 1, 2] = source[:, 2], -source[:, 0]
    skew_source[:, 2, 0], skew_source[:, 2, 1] = -source[:, 1], source[:, 0]
    for _ in range(max_iterations):
        rotation = transform[:3, :3]
        moved = source @ rotation.T + transform[:3, 3]
        distance, nearest = target.tree.query(moved, distance_upper_bound=max_correspondence_distance)
        matched = np.isfinite(distance)
        inliers = int(matched.sum())
        if inliers < 6:
            break
        index = nearest[matched]
        combined = target.covariances(index) + rotation @ source_covariances[matched] @ rotation.T
        weight = symmetric_inverse(combined)
        residual = target.means[index] - moved[matched]
        # d(residual)/d(rotation, translation) of T exp(xi) applied to the source point.
        jacobian = np.concatenate(
            [rotation @ skew_source[matched], np.broadcast_to(-rotation, (inliers, 3, 3))], axis=2
        )
        weighted = weight @ jacobian
        hessian = np.einsum("nia,nib->ab", jacobian, weighted)
        gradient = np.einsum("nia,ni->a", weighted, residual)
        try:
            step = -np.linalg.solve(hessian, gradient)
        except np.linalg.LinAlgError:
            # Exactly singular (a source on a line through the origin: no rotation about it
            # moves a point): the least-norm step, none along what nothing constrains, as
            # small_gicp's LDLT solve does.
            step = -np.linalg.lstsq(hessian, gradient, rcond=None)[0]
        update = np.eye(4)
        update[:3, :3] = rotation_matrix(step[:3])
        update[:3, 3] = step[3:]
        transform = transform @ update
        if np.linalg.norm(step[:3]) < np.radians(0.1) and np.linalg.norm(step[3:]) < 1e-3:
            break
    return Registration(transform, hessian, inliers)
