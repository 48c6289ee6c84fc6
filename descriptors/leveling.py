"""Levelling a place on its ground before it is described.

A place cloud is in its keyframe's sensor frame. A sensor mounted pitched (randomized worlds
draw -10 to 20 deg) or driven on a slope tilts that frame, and by a different amount for a
revisit driven the other way (the tilt turns with the heading): 11 deg of pitch moves a point
20 m ahead by 4 m in height, which is the quantity Scan Context, MSCD and the cylindrical
image are made of. Levelling turns the cloud, about the sensor, so that the ground around the
keyframe is horizontal; yaw is kept (the turn is the smallest one that makes the ground normal
vertical), so descriptors stay comparable under the yaw their ``compare`` searches.

The ground is the lowest point of each ``cell`` x ``cell`` column within ``radius`` of the
sensor, a plane fitted through them by least squares, then refitted on those within
``tolerance`` of it (twice), so that trunks, walls and canopy that reach down into a column do
not pull it. Both visits of a place see the same local ground, so levelling on it (not on
gravity, which no LiDAR bag gives) makes them agree on a slope too.
"""

from __future__ import annotations

import numpy as np

MAX_TILT = np.radians(35.0)  # a steeper fit is a wall or a staircase, not the ground: no turn


def ground_normal(points: np.ndarray, radius: float = 20.0, cell: float = 2.0, tolerance: float = 0.3,
                  min_cells: int = 8) -> np.ndarray | None:
    """Unit normal (z > 0) of the ground plane under the sensor, or None when fewer than
    ``min_cells`` columns hold points or the fit is steeper than ``MAX_TILT``."""
    xy = points[:, :2]
    near = np.einsum("ij,ij->i", xy, xy) < radius * radius
    if near.sum() < min_cells:
        return None
    p = points[near]
    cells = np.floor(p[:, :2] / cell).astype(np.int64)
    key = cells[:, 0] * 1_000_003 + cells[:, 1]
    order = np.lexsort((p[:, 2], key))
    first = order[np.r_[True, key[order][1:] != key[order][:-1]]]
    lowest = p[first]
    if len(lowest) < min_cells:
        return None
    keep = np.ones(len(lowest), dtype=bool)
    for _ in range(3):
        design = np.c_[lowest[keep, :2], np.ones(keep.sum())]
        coefficients, *_ = np.linalg.lstsq(design, lowest[keep, 2], rcond=None)
        residual = lowest[:, 2] - np.c_[lowest[:, :2], np.ones(len(lowest))] @ coefficients
        # Columns whose lowest point is well above the plane (a trunk, the underside of a
        # canopy, a table) or below it (a ditch, a return through glass) do not vote again.
        new_keep = np.abs(residual) < tolerance
        if new_keep.sum() < min_cells:
            break
        keep = new_keep
    a, b = coefficients[0], coefficients[1]
    normal = np.array([-a, -b, 1.0])
    normal /= np.linalg.norm(normal)
    if np.arccos(normal[2]) > MAX_TILT:
        return None
    return normal


def leveling_rotation(normal: np.ndarray | None) -> np.ndarray:
    """The smallest rotation turning ``normal`` onto +z (identity for None)."""
    if normal is None:
        return np.eye(3)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(normal, z)
    sine = np.linalg.norm(axis)
    cosine = float(np.dot(normal, z))
    if sine < 1e-12:
        return np.eye(3)
    k = axis / sine
    skew = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + sine * skew + (1 - cosine) * skew @ skew


def level(points: np.ndarray) -> np.ndarray:
    """``points`` turned about the sensor so that their ground is horizontal (unchanged where
    no ground is found)."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return points
    rotation = leveling_rotation(ground_normal(points))
    return points @ rotation.T
