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

Everything is numpy and small_gicp's KD-tree searches, on one thread (threads per query cost
more than the searches of a few thousand points); the Gauss-Newton sums are numpy's over the
points in a fixed order (each matrix product is of 3-vectors, never split across threads), so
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
    ``tree``, small_gicp's KD-tree of them) of each query. A cloud of fewer than three points
    has no shape: identity (what small_gicp gives a point without enough neighbours)."""
    count = min(NEIGHBOURS, len(points))
    if count < 3:
        return np.broadcast_to(np.eye(3), (len(queries), 3, 3)).copy()
    neighbours, _ = tree.batch_knn_search(queries, count, num_threads=1)
    return model(neighbourhood_covariances(points, neighbours.astype(np.intp)))


def _kd_tree(points: np.ndarray):
    """small_gicp's KD-tree (exact searches; about twice as fast as scipy's on these clouds)."""
    import small_gicp

    return small_gicp.KdTree(points, num_threads=1)


def cloud_covariances(points: np.ndarray, model: Model = shape_covariances) -> np.ndarray:
    """(N,3,3) the registration model of every point's neighbourhood in its own cloud."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    return _model_of_neighbourhoods(points, _kd_tree(points), points, model)


class NearestMeanTarget:
    """The local map's voxel means as a registration target: a KD-tree, and each mean's
    covariance made when a correspondence first needs it (a scan touches a fraction of the
    map)."""

    def __init__(self, means: np.ndarray, model: Model = shape_covariances) -> None:
        self.means = np.ascontiguousarray(means, dtype=np.float64)
        self.model = model
        self.tree = _kd_tree(self.means)
        self._covariances = np.zeros((len(self.means), 3, 3))
        self._known = np.zeros(len(self.means), dtype=bool)

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The index of each point's nearest mean and the squared distance to it."""
        index, squared = self.tree.batch_knn_search(points, 1, num_threads=1)
        return index[:, 0].astype(np.intp), squared[:, 0]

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


def _rotated_into(rotation: np.ndarray, symmetric: np.ndarray) -> np.ndarray:
    """(M,3,3) R^T C R of symmetric C, as two (3M,3) x (3,3) products: (C R)^T R = R^T C R
    (a quarter of the cost of broadcasting the 3x3 products)."""
    count = len(symmetric)
    right = (symmetric.reshape(-1, 3) @ rotation).reshape(count, 3, 3)
    return (right.transpose(0, 2, 1).reshape(-1, 3) @ rotation).reshape(count, 3, 3)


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
    if len(target.means) == 0:
        return Registration(transform, hessian, inliers)
    skew_source = np.zeros((len(source), 3, 3))
    skew_source[:, 0, 1], skew_source[:, 0, 2] = -source[:, 2], source[:, 1]
    skew_source[:, 1, 0], skew_source[:, 1, 2] = source[:, 2], -source[:, 0]
    skew_source[:, 2, 0], skew_source[:, 2, 1] = -source[:, 1], source[:, 0]
    for _ in range(max_iterations):
        rotation = transform[:3, :3]
        moved = source @ rotation.T + transform[:3, 3]
        nearest, squared = target.nearest(moved)
        matched = squared <= max_correspondence_distance**2
        inliers = int(matched.sum())
        if inliers < 6:
            break
        index = nearest[matched]
        # Everything in the source frame: with S = [s]x, the residual m - (R s + t) has the
        # Jacobian R [S, -I] in (rotation, translation), so J^T W J = [S, -I]^T W~ [S, -I]
        # with W~ = R^T W R = (R^T C_target R + C_source)^-1, and J^T W r = [S, -I]^T W~ R^T r.
        weight = symmetric_inverse(_rotated_into(rotation, target.covariances(index)) + source_covariances[matched])
        residual = (target.means[index] - moved[matched]) @ rotation
        weighted_residual = np.einsum("nij,nj->ni", weight, residual)
        skew = skew_source[matched]
        skew_weight = skew @ weight  # S W~; S^T W~ S = S W~ S^T as S^T = -S
        hessian = np.empty((6, 6))
        hessian[:3, :3] = (skew_weight @ skew.transpose(0, 2, 1)).sum(axis=0)
        hessian[:3, 3:] = skew_weight.sum(axis=0)
        hessian[3:, :3] = hessian[:3, 3:].T
        hessian[3:, 3:] = weight.sum(axis=0)
        gradient = np.concatenate([
            -np.einsum("nij,nj->i", skew, weighted_residual), -weighted_residual.sum(axis=0),
        ])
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
