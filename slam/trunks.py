"""Tree trunks in an orchard map, and the rows they stand in.

Trunks: the map points in a height band above the ground (``slam.ground``) that is clear of
grass and weeds below and of the canopy above (0.35-0.65 m by default: a trained apple
trunk's clear stem), linked into clusters by ``link_distance`` (only the points of vertical
stems: see ``detect_trunks``); a cluster is a trunk when it is trunk-sized (90 % of its
points within ``max_radius`` of its centre), has ``min_points`` points, rises through 40 %
of the band (a weed tuft poking into its bottom does not) and has a canopy above it (fence
posts have none; trellis posts stand in the canopy and count). Its centre and radius are
medians of its points (see ``_trunk_centre``): rough at the map voxel's resolution.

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
    canopy_band: tuple[float, float] = (1.8, 3.5),
    canopy_radius: float = 0.6,
    min_canopy_points: int = 10,
) -> Trunks:
    """Trunks and their rows (see the module docstring). A stem is a trunk only with a
    canopy over it: ``min_canopy_points`` map points in ``canopy_band`` within
    ``canopy_radius`` of its centre (0: no such check), which fence and gate posts lack."""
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
    vertical = top - bottom >= 0.4 * (high - low)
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
        if h[members].max() - h[members].min() < 0.4 * (high - low):
            continue
        fit = _trunk_centre(xy[members])
        # Trunk-sized: a stray weed blade linked to it may stick out, 90 % of it may not.
        if np.percentile(np.linalg.norm(xy[members] - fit[0], axis=1), 90) > max_radius:
            continue
        centres.append(fit[0])
        radii.append(fit[1])
        sizes.append(len(members))
    if not centres:
        return empty
    centres, radii, sizes = np.array(centres), np.array(radii), np.array(sizes, dtype=np.int64)
    if min_canopy_points > 0:
        all_points = np.asarray(points, dtype=np.float64)
        above = (height_above >= canopy_band[0]) & (height_above <= canopy_band[1])
        canopy = cKDTree(all_points[above, :2]).query_ball_point(centres, canopy_radius, return_length=True) \
            if above.any() else np.zeros(len(centres), dtype=np.int64)
        keep = np.asarray(canopy) >= min_canopy_points
        centres, radii, sizes = centres[keep], radii[keep], sizes[keep]
        if not len(centres):
            return empty
    rows, direction = assign_rows(centres, row_gap=row_gap, min_row_trunks=min_row_trunks)
    return Trunks(centres, radii, sizes, rows, direction)


def _trunk_centre(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre, radius) of a cluster: the coordinate-wise median and the median distance
    from it. At the map's one point per voxel (0.125 m against a 5 cm trunk) a circle fit
    has too few points on the bark: on a simulated orchard's build (tests/test_grid.py) it
    put the centres 4.5 cm off (median) and doubled the 5 cm radii, where the medians are
    3.8 cm off and 1.9 cm off the radius."""
    centre = np.median(xy, axis=0)
    return centre, float(np.median(np.linalg.norm(xy - centre, axis=1)))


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
