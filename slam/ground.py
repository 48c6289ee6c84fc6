"""The ground under a map: a height surface fitted to the lowest points, and each point's
height above it.

A fixed z threshold fails on any slope (an orchard falling 2 m over its length puts the far
headland's grass at the near end's trunk height), so ground and obstacles are told apart by
the height above a surface fitted locally:

1. per ``cell`` (1 m), a low percentile of the points' z: the ground where the cell sees any;
2. a progressive morphological filter (grey openings of growing windows, after Zhang et al.
   2003) drops the cells whose lowest points are an object's top, not the ground: a cell
   standing out of the opened surface by more than the height a slope of ``max_slope`` climbs
   over the window is not ground (roofs, canopy-only cells, wall tops where the floor
   behind is hidden);
3. the cells left are the observed ground; the others are interpolated (linearly inside the
   observed ones, nearest outside) so that every point gets a height above ground.

Frame: the map's z is the first scan's up. A sensor mounted tilted by the terrain's roll and
pitch at the first scan tilts the whole map by that; the local fit absorbs it like a slope.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GroundSurface:
    """Ground height on a regular grid of cells; cell ``[row, col]`` covers
    ``origin + (col, row) * cell`` to ``origin + (col + 1, row + 1) * cell`` (x, y)."""

    origin: np.ndarray  # (2,) x, y of the corner of cell [0, 0]
    cell: float
    height: np.ndarray  # (rows, cols) ground z at the cell centres, filled everywhere
    observed: np.ndarray  # (rows, cols) bool: the ground was measured there (not interpolated)

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Ground z under each (x, y), bilinear between the cell centres (edge cells extended)."""
        from scipy.ndimage import map_coordinates

        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        col = (xy[:, 0] - self.origin[0]) / self.cell - 0.5
        row = (xy[:, 1] - self.origin[1]) / self.cell - 0.5
        return map_coordinates(self.height, [row, col], order=1, mode="nearest")

    def height_above(self, points: np.ndarray) -> np.ndarray:
        """(N,) height of each point above the ground under it (negative below)."""
        points = np.asarray(points)
        return points[:, 2] - self.height_at(points[:, :2])


def fit_ground(
    points: np.ndarray,
    cell: float = 1.0,
    percentile: float = 5.0,
    max_slope: float = 0.3,
    height_tolerance: float = 0.3,
    max_window: float = 16.0,
    min_points: int = 3,
) -> GroundSurface:
    """The ground surface of a map cloud (see the module docstring).

    ``percentile`` of each cell's z is its ground candidate (low, not the minimum, so a few
    noise points below the ground do not drag it down); ``height_tolerance`` is how far a
    ground cell may stand above the opened surface on flat ground (clods, grass, the
    percentile's spread in a cell); windows grow by doubling up to ``max_window`` metres, the
    largest object the filter removes.
    """
    from scipy.ndimage import grey_dilation, grey_erosion

    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        raise ValueError("no points to fit a ground to")
    origin = np.floor(points[:, :2].min(axis=0) / cell) * cell
    col = np.floor((points[:, 0] - origin[0]) / cell).astype(np.int64)
    row = np.floor((points[:, 1] - origin[1]) / cell).astype(np.int64)
    shape = (int(row.max()) + 1, int(col.max()) + 1)
    flat = row * shape[1] + col

    # Per-cell percentile of z: sort by (cell, z), pick the rank inside each cell's run.
    order = np.lexsort((points[:, 2], flat))
    cells, starts, counts = np.unique(flat[order], return_index=True, return_counts=True)
    rank = starts + np.floor((counts - 1) * (percentile / 100.0)).astype(np.int64)
    low = np.full(shape[0] * shape[1], np.nan)
    # A map too sparse for min_points anywhere still gets a ground from what it has.
    keep = counts >= min(min_points, int(counts.max()))
    low[cells[keep]] = points[order[rank[keep]], 2]
    low = low.reshape(shape)

    # Progressive morphological filter over the cells that have points. Empty cells are
    # +inf for the erosion (they never lower the minimum) and -inf for the dilation.
    ground = np.isfinite(low)
    surface = np.where(ground, low, np.inf)
    half = 1
    while half * cell <= max_window / 2.0:
        size = 2 * half + 1
        eroded = grey_erosion(surface, size=(size, size), mode="nearest")
        opened = grey_dilation(np.where(np.isfinite(eroded), eroded, -np.inf), size=(size, size), mode="nearest")
        threshold = height_tolerance + max_slope * half * cell
        ground &= ~(surface - opened > threshold)
        # The next, larger window opens the surface already opened: what this window flattened
        # stays flat, as in the progressive filter.
        surface = np.where(np.isfinite(surface) & np.isfinite(opened), np.minimum(surface, opened), surface)
        half *= 2
    if not ground.any():
        raise ValueError("no ground found under the map")
    height = _fill(np.where(ground, low, np.nan))
    return GroundSurface(origin=origin, cell=float(cell), height=height, observed=ground)


def _fill(values: np.ndarray) -> np.ndarray:
    """NaN cells filled: linear interpolation between the known cells, nearest outside them."""
    from scipy.interpolate import griddata
    from scipy.ndimage import distance_transform_edt

    known = np.isfinite(values)
    if known.all():
        return values
    filled = values.copy()
    rows, cols = np.nonzero(known)
    if known.sum() >= 3 and np.linalg.matrix_rank(np.column_stack([rows, cols, np.ones_like(rows)])) == 3:
        missing = np.nonzero(~known)
        filled[missing] = griddata((rows, cols), values[known], missing, method="linear")
    still = ~np.isfinite(filled)
    if still.any():
        nearest = distance_transform_edt(~known, return_distances=False, return_indices=True)
        filled[still] = values[nearest[0][still], nearest[1][still]]
    return filled


def ground_mask(height_above: np.ndarray, tolerance: float) -> np.ndarray:
    """Points within ``tolerance`` of the ground surface (above or below) are ground."""
    return np.abs(height_above) <= tolerance
