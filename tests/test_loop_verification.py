"""Loop verification knows its own uncertainty: the point-to-plane information of an alignment,
and the restarts that expose a place matching in more than one way."""

from __future__ import annotations

import numpy as np
import pytest

from slam.config import load_config
from slam.registration import (
    align_clouds, competing_fit, measurement_information, plane_information, prepare_cloud, tangent_offset,
)


def _pose(x: float, y: float, yaw_deg: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:2, 3] = (x, y)
    return pose


def _plane(rng: np.random.Generator, centre, u, v, size_u: float, size_v: float, n: int) -> np.ndarray:
    a = rng.uniform(-size_u / 2, size_u / 2, n)
    b = rng.uniform(-size_v / 2, size_v / 2, n)
    return np.asarray(centre) + a[:, None] * np.asarray(u) + b[:, None] * np.asarray(v)


def _corridor(rng: np.random.Generator) -> np.ndarray:
    """Two walls 2.4 m apart and a floor, 40 m along x: nothing faces along the axis."""
    x, y, z = np.eye(3)
    return np.vstack([
        _plane(rng, (0, 1.2, 1.0), x, z, 40, 2.0, 6000),
        _plane(rng, (0, -1.2, 1.0), x, z, 40, 2.0, 6000),
        _plane(rng, (0, 0, 0), x, y, 40, 2.4, 6000),
    ])


def _trees(rng: np.random.Generator, spacing: float, jitter: float) -> np.ndarray:
    """Two rows of trees along x, 3.5 m apart, on a floor: each a trunk and a round canopy
    (points on a sphere), identical and evenly spaced unless ``jitter`` moves them and
    varies their canopies."""
    x, y, _ = np.eye(3)
    clouds = [_plane(rng, (0, 0, 0), x, y, 30, 7.0, 6000)]
    for row in (-1.75, 1.75):
        for centre in np.arange(-14, 14.01, spacing):
            cx = centre + rng.uniform(-jitter, jitter)
            radius = 0.5 + rng.uniform(-jitter, jitter) * 0.5
            angle = rng.uniform(0, 2 * np.pi, 100)
            clouds.append(np.column_stack([cx + 0.1 * np.cos(angle), row + 0.1 * np.sin(angle),
                                           rng.uniform(0, 1.0, 100)]))
            direction = rng.normal(size=(400, 3))
            direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            clouds.append(np.array([cx, row, 1.0 + radius]) + radius * direction)
    return np.vstack(clouds)


def _verification():
    return load_config("orchard").loops.verification


def test_plane_information_is_the_jacobian_of_point_to_plane_residuals() -> None:
    rng = np.random.default_rng(0)
    sources = rng.normal(size=(50, 3)) * 5
    normals = rng.normal(size=(50, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    transform = _pose(1.0, -2.0, 40.0)
    targets = sources @ transform[:3, :3].T + transform[:3, 3]

    def residuals(xi: np.ndarray) -> np.ndarray:
        from slam.geometry import rotation_matrix

        perturbed = np.eye(4)
        perturbed[:3, :3] = rotation_matrix(xi[:3])
        perturbed[:3, 3] = xi[3:]
        moved = transform @ perturbed
        return np.sum(normals * (sources @ moved[:3, :3].T + moved[:3, 3] - targets), axis=1)

    jacobian = np.column_stack([
        (residuals(step) - residuals(-step)) / 2e-6 for step in np.eye(6) * 1e-6
    ])
    assert np.allclose(plane_information(sources, normals, transform), jacobian.T @ jacobian, rtol=1e-5, atol=1e-6)


def test_a_corridor_alignment_says_it_cannot_measure_along_the_axis() -> None:
    rng = np.random.default_rng(1)
    ver = _verification()
    cloud = _corridor(rng)
    src, tgt = prepare_cloud(cloud, ver), prepare_cloud(cloud + rng.normal(scale=0.01, size=cloud.shape), ver)
    alignment = align_clouds(src, tgt, _pose(0.3, 0.1, 2.0), ver)
    translation = alignment.information[3:, 3:]
    assert translation[0, 0] < 0.01 * translation[1, 1]
    covariance = np.linalg.inv(measurement_information(alignment, ver))
    # Along the corridor the loop's standard deviation is decimetres (the walls' ends and the
    # normals' noise constrain it a little); across it, centimetres.
    along, across = np.sqrt(covariance[3, 3]), np.sqrt(covariance[4, 4])
    assert along > 0.1 and along > 5 * across


def test_restarts_expose_a_row_of_like_trees_and_pass_a_distinct_place() -> None:
    rng = np.random.default_rng(2)
    ver = _verification()
    periodic = _trees(rng, spacing=1.5, jitter=0.0)
    src = prepare_cloud(periodic, ver)
    tgt = prepare_cloud(periodic + rng.normal(scale=0.01, size=periodic.shape), ver)
    alignment = align_clouds(src, tgt, _pose(0.2, 0.1), ver)
    reason = competing_fit(src, tgt, alignment, ver)
    assert reason is not None and reason.startswith("ambiguous")

    distinct = _trees(rng, spacing=1.5, jitter=0.5)  # irregular trunks: one fit only
    src = prepare_cloud(distinct, ver)
    tgt = prepare_cloud(distinct + rng.normal(scale=0.01, size=distinct.shape), ver)
    alignment = align_clouds(src, tgt, _pose(0.2, 0.1), ver)
    assert np.linalg.norm(alignment.transform[:3, 3]) < 0.1
    assert competing_fit(src, tgt, alignment, ver) is None


def test_a_restart_sliding_along_a_corridor_is_not_a_competitor() -> None:
    """It ends elsewhere, but only along the axis the information leaves free."""
    rng = np.random.default_rng(3)
    ver = _verification()
    cloud = _corridor(rng)
    src, tgt = prepare_cloud(cloud, ver), prepare_cloud(cloud + rng.normal(scale=0.01, size=cloud.shape), ver)
    alignment = align_clouds(src, tgt, _pose(0.0, 0.1), ver)
    assert competing_fit(src, tgt, alignment, ver) is None


def test_tangent_offset_inverts_a_right_perturbation() -> None:
    a, b = _pose(1.0, 2.0, 30.0), _pose(1.5, 2.0, 32.0)
    delta = tangent_offset(a, b)
    assert delta[2] == pytest.approx(np.radians(2.0))
    assert np.allclose((np.linalg.inv(a) @ b)[:3, 3], delta[3:])
