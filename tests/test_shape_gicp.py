"""The registration model of nearest-mean GICP (slam.odometry.shape_gicp): surfaces as planes,
scatter as itself, and what that buys on ground with tufts."""

from __future__ import annotations

import numpy as np
from slam.geometry import voxel_centroids
from slam.odometry.shape_gicp import (
    PLANE_EIGENVALUES, NearestMeanTarget, align, cloud_covariances, least_eigenvectors, shape_covariances,
    symmetric_eigenvalues, symmetric_inverse,
)


def _covariance(points: np.ndarray) -> np.ndarray:
    return np.cov(points.T)[None]


def test_planes_and_lines_get_the_plane_model_and_scatter_keeps_its_own() -> None:
    rng = np.random.default_rng(3)
    plane = np.c_[rng.uniform(-0.5, 0.5, (50, 2)), rng.normal(0, 0.005, 50)]
    line = np.c_[rng.uniform(-0.5, 0.5, 50), rng.normal(0, 0.005, (50, 2))]
    blob = rng.normal(0, 0.15, (50, 3))
    for surface in (plane, line):
        eigenvalues, vectors = np.linalg.eigh(shape_covariances(_covariance(surface))[0])
        assert np.allclose(eigenvalues, PLANE_EIGENVALUES)
        # The normal is the direction the points spread least along (z for the plane).
        assert abs(vectors[2, 0]) > 0.9 or surface is line
    scatter = _covariance(blob)
    assert np.allclose(shape_covariances(scatter), scatter)
    # A thin blob is floored at the plane model's thickness, never below.
    flat_blob = blob * [1.0, 1.0, 0.01] + rng.normal(0, 1e-4, blob.shape)
    assert np.linalg.eigvalsh(shape_covariances(_covariance(flat_blob))[0]).min() >= PLANE_EIGENVALUES[0] - 1e-12


def _ground_with_tufts(rng: np.random.Generator, tufts: np.ndarray) -> np.ndarray:
    """Voxel means (0.35 m) of a flat ground and of blobs of canopy/grass on it, sampled anew."""
    ground = np.c_[rng.uniform(-10, 10, (6000, 2)), rng.normal(0, 0.01, 6000)]
    blobs = (tufts[:, None, :] + rng.normal(0, 0.12, (len(tufts), 60, 3))).reshape(-1, 3)
    return voxel_centroids(np.r_[ground, blobs], 0.35)[0]


def _plane_model(covariances: np.ndarray) -> np.ndarray:
    _, vectors = np.linalg.eigh(covariances)
    return np.einsum("mij,j,mkj->mik", vectors, PLANE_EIGENVALUES, vectors)


def test_scatter_holds_the_position_that_planes_lose() -> None:
    """On flat ground only the tufts hold the horizontal position. Modelled as planes of
    arbitrary normals (what GICP does with every neighbourhood) they pull the fit off;
    modelled as blobs they hold it: over six random scenes the horizontal error is less
    than half, and below 1 cm in each."""
    errors: dict[str, list[float]] = {"shape": [], "plane": []}
    offset = np.array([0.15, -0.10, 0.0])
    for seed in range(6):
        rng = np.random.default_rng(seed)
        tufts = np.c_[rng.uniform(-8, 8, (40, 2)), rng.uniform(0.1, 0.4, 40)]
        target_points = _ground_with_tufts(rng, tufts)
        source = _ground_with_tufts(rng, tufts) - offset  # the offset maps it back onto the target
        for model in errors:
            regularize = _plane_model if model == "plane" else shape_covariances
            target = NearestMeanTarget(target_points, model=regularize)
            covariances = cloud_covariances(source, model=regularize)
            result = align(target, source, covariances, np.eye(4), 1.0, 40)
            errors[model].append(float(np.linalg.norm(result.T_target_source[:2, 3] - offset[:2])))
    assert max(errors["shape"]) < 0.01, errors
    assert sum(errors["shape"]) < 0.5 * sum(errors["plane"]), errors


def test_closed_forms_match_lapack() -> None:
    """The closed-form eigenvalues, least eigenvectors and inverses of symmetric 3x3 matrices
    agree with numpy's LAPACK ones, on blobs, planes, lines and a repeated eigenvalue."""
    rng = np.random.default_rng(5)
    shapes = [rng.normal(0, 1, (300, 8, 3)) * scale for scale in ([1, 1, 1], [1, 1, 0.01], [1, 0.01, 0.01])]
    matrices = np.concatenate([np.einsum("mki,mkj->mij", s, s) / 7 for s in shapes] + [np.eye(3)[None] * 0.2])
    values, vectors = np.linalg.eigh(matrices)
    assert np.allclose(symmetric_eigenvalues(matrices), values, atol=1e-9)
    least = least_eigenvectors(matrices, values[:, 0])
    residual = np.einsum("mij,mj->mi", matrices, least) - values[:, :1] * least
    assert np.allclose(np.linalg.norm(least, axis=1), 1.0) and np.abs(residual).max() < 1e-7
    spd = matrices[:-1] + 1e-3 * np.eye(3)
    assert np.allclose(symmetric_inverse(spd) @ spd, np.eye(3), atol=1e-7)


def test_a_source_on_a_line_registers_without_a_singular_solve() -> None:
    """Points on the x axis leave the rotation about it unconstrained (an exactly zero row of
    the Hessian): the step moves only what they constrain, and the offset across is found."""
    line = np.c_[np.linspace(0.0, 10.0, 50), np.zeros(50), np.zeros(50)]
    offset = np.array([0.0, 0.02, -0.03])
    result = align(NearestMeanTarget(line + offset), line, cloud_covariances(line), np.eye(4), 1.0, 10)
    assert np.all(np.isfinite(result.T_target_source))
    assert np.allclose(result.T_target_source[1:3, 3], offset[1:], atol=1e-6)
    assert np.allclose(result.T_target_source[:3, :3], np.eye(3), atol=1e-9)
