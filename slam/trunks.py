"""Tree trunks in an orchard map, and the rows they stand in.

Trunks: the map points in a height band above the ground (``slam.ground``) that is clear of
grass and weeds below and of the canopy above (0.35-0.65 m by default: a trained apple
trunk's clear stem), linked into clusters by ``link_distance`` (only points in a vertical stem of points: see
``detect_trunks``); a cluster is a trunk when it
is trunk-sized (every point within ``max_radius`` of its centre), has ``min_points`` points
and rises through at least half the band (a weed tuft poking into its bottom does not). Its
centre is a least-squares circle fit (Kasa) where the points go round enough of the trunk to
fix one, else their centroid (a trunk seen from one side; biased towards the sensor by less
than its radius).

Rows: the along-row direction is the dominant orientation of each trunk's links to its two
nearest trunks (neighbours in a row stand closer than rows do: the doubled-angle mean of
those links); rows are the groups of trunks' offsets across that direction, split where
consecutive offsets leave a gap wider than ``row_gap``. Groups with fewer than
``min_row_trunks`` trunks are no row (row -1: headland posts, bins, a fence).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Trunks:
    xy: np.ndarray  # (K, 2) centres (map frame)
    radius: np.ndarray  # (K,) fitted radius (m); rough at the map voxel's resolution
    points: np.ndarray  # (K,) map points in the band that made each trunk
    row: np.ndarray  # (K,) row index, numbered across the rows in order; -1: in no row
    row_direction: np.ndarray | None  # (2,) unit vector along the rows, None when no row was found

    def __len__(self) -> int:
        return len(self.xy)


def detect_trunks(
    points: np.ndarray,
    height_above: np.ndarray,
    band: tuple[float, float] = (0.35, 0.65),
    link_distance: float = 0.15,
    max_radius: float = 0.3,
    min_points: int = 3,
    row_gap: float = 0.5,
    min_row_trunks: int = 3,
) -> Trunks:
    """Trunks and their rows (see the module docstring)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    low, high = band
    if not 0 <= low < high:
        raise ValueError("the trunk band needs 0 <= low < high")
    in_band = (height_above >= low) & (height_above <= high)
    xy = np.asarray(points, dtype=np.float64)[in_band, :2]
    h = np.asarray(height_above, dtype=np.float64)[in_band]
    empty = Trunks(np.empty((0, 2)), np.empty(0), np.empty(0, np.int64), np.empty(0, np.int64), None)
    if len(xy) < min_points:
        return empty
    # Only points with others above or below them within ``link_distance`` (a vertical stem)
    # take part: a trellis wire or an irrigation hose runs level from trunk to trunk, and
    # would chain a whole row into one cluster.
    pairs = cKDTree(xy).query_pairs(link_distance, output_type="ndarray")
    top, bottom = h.copy(), h.copy()
    for a, b in (pairs.T, pairs.T[::-1]):
        np.maximum.at(top, a, h[b])
        np.minimum.at(bottom, a, h[b])
    vertical = top - bottom >= 0.5 * (high - low)
    xy, h = xy[vertical], h[vertical]
    if len(xy) < min_points:
        return empty
    pairs = cKDTree(xy).query_pairs(link_distance, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(xy), len(xy)))
    n_clusters, label = connected_components(graph, directed=False)
    order = np.argsort(label, kind="stable")
    starts = np.flatnonzero(np.diff(label[order], prepend=-1))
    centres, radii, sizes = [], [], []
    for members in np.split(order, starts[1:]):
        if len(members) < min_points:
            continue
        if h[members].max() - h[members].min() < 0.5 * (high - low):
            continue
        fit = _trunk_centre(xy[members])
        if fit is None or np.linalg.norm(xy[members] - fit[0], axis=1).max() > max_radius:
            continue
        centres.append(fit[0])
        radii.append(fit[1])
        sizes.append(len(members))
    if not centres:
        return empty
    centres = np.array(centres)
    rows, direction = assign_rows(centres, row_gap=row_gap, min_row_trunks=min_row_trunks)
    return Trunks(centres, np.array(radii), np.array(sizes, dtype=np.int64), rows, direction)


def _trunk_centre(xy: np.ndarray) -> tuple[np.ndarray, float] | None:
    """(centre, radius) of a cluster: the Kasa circle fit when the points span at least a
    third of a circle round it with a plausible radius, else the centroid and the points'
    RMS distance from it."""
    centroid = xy.mean(axis=0)
    if len(xy) >= 5:
        d = xy - centroid
        A = np.column_stack([2 * d, np.ones(len(d))])
        b = (d * d).sum(axis=1)
        solution, *_ = np.linalg.lstsq(A, b, rcond=None)
        centre = centroid + solution[:2]
        radius_sq = solution[2] + solution[:2] @ solution[:2]
        if radius_sq > 0:
            radius = float(np.sqrt(radius_sq))
            angles = np.sort(np.arctan2(*(xy - centre).T[::-1]))
            largest_gap = np.max(np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi])))
            if 0.02 <= radius <= 0.3 and largest_gap <= 2 * np.pi * 2 / 3:
                return centre, radius
    return centroid, float(np.sqrt(((xy - centroid) ** 2).sum(axis=1).mean()))


def assign_rows(xy: np.ndarray, row_gap: float = 0.5, min_row_trunks: int = 3) -> tuple[np.ndarray, np.ndarray | None]:
    """(row per trunk, unit along-row direction) of trunk centres (see the module docstring)."""
    from scipy.spatial import cKDTree

    xy = np.asarray(xy, dtype=np.float64)
    rows = np.full(len(xy), -1, dtype=np.int64)
    if len(xy) < max(min_row_trunks, 3):
        return rows, None
    _, neighbours = cKDTree(xy).query(xy, k=3)
    links = (xy[neighbours[:, 1:]] - xy[:, None, :]).reshape(-1, 2)
    angle = np.arctan2(links[:, 1], links[:, 0])
    # Doubled angles: a link and its reverse vote for the same orientation.
    mean = np.exp(2j * angle).mean()
    theta = np.angle(mean) / 2.0
    direction = np.array([np.cos(theta), np.sin(theta)])
    # A deterministic sign: along +y when the rows run more north-south, else along +x.
    if direction[np.argmax(np.abs(direction))] < 0:
        direction = -direction
    normal = np.array([-direction[1], direction[0]])
    offset = xy @ normal
    order = np.argsort(offset)
    split = np.flatnonzero(np.diff(offset[order]) > row_gap) + 1
    next_row = 0
    for group in np.split(order, split):
        if len(group) >= min_row_trunks:
            rows[group] = next_row
            next_row += 1
    return rows, direction
