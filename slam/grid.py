"""A 2D navigation grid from a map cloud: free where ground was seen, occupied where
something stands in the robot's height band above the ground, unknown elsewhere.

Heights are above the fitted ground (``slam.ground``), so a slope is neither an obstacle nor
hides one. Occupied: at least ``min_obstacle_points`` points between ``obstacle_min_height``
(above grass and clods) and ``robot_height`` (what the robot would hit; a canopy or a
ceiling above it is not an obstacle). Free: ground observed in the cell, and no obstacle. The
ground points leave gaps between them (one point per map voxel, and the rings a spinning
LiDAR draws on the ground are tens of centimetres apart a few metres out): the
observed-ground mask is closed (dilated, then eroded) by ``fill_radius``, which fills gaps up
to twice that wide without growing the free area past its edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FREE, OCCUPIED, UNKNOWN = 0, 100, -1  # nav_msgs/OccupancyGrid values


@dataclass(frozen=True)
class OccupancyGrid:
    """``cells[row, col]`` covers x in ``origin_x + col * resolution`` + [0, resolution) and
    y likewise by row: row 0 is the lowest y (as nav_msgs/OccupancyGrid; an image's row 0 is
    its top, so a PGM stores the rows reversed)."""

    origin: np.ndarray  # (2,) x, y of the corner of cell [0, 0] (map frame)
    resolution: float
    cells: np.ndarray  # (rows, cols) int8: FREE, OCCUPIED or UNKNOWN

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) index of each (x, y); may lie outside the grid."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        col = np.floor((xy[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        row = np.floor((xy[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        return row, col

    def value_at(self, xy: np.ndarray) -> np.ndarray:
        """Cell value under each (x, y); UNKNOWN outside the grid."""
        row, col = self.cell_of(xy)
        inside = (row >= 0) & (row < self.cells.shape[0]) & (col >= 0) & (col < self.cells.shape[1])
        out = np.full(len(row), UNKNOWN, dtype=np.int8)
        out[inside] = self.cells[row[inside], col[inside]]
        return out

    def counts(self) -> dict[str, int]:
        return {
            "free": int((self.cells == FREE).sum()),
            "occupied": int((self.cells == OCCUPIED).sum()),
            "unknown": int((self.cells == UNKNOWN).sum()),
        }


def occupancy_grid(
    points: np.ndarray,
    height_above: np.ndarray,
    resolution: float = 0.1,
    ground_tolerance: float = 0.15,
    obstacle_min_height: float = 0.25,
    robot_height: float = 1.5,
    min_obstacle_points: int = 2,
    fill_radius: float = 0.3,
    margin: float = 1.0,
) -> OccupancyGrid:
    """The grid of a map cloud, given each point's height above the ground (see the module
    docstring); it spans the points' x, y plus ``margin`` metres of unknown on every side."""
    from scipy.ndimage import binary_closing

    points = np.asarray(points, dtype=np.float64)
    height_above = np.asarray(height_above, dtype=np.float64)
    if len(points) == 0:
        raise ValueError("no points to make a grid from")
    if not 0 <= ground_tolerance < obstacle_min_height < robot_height:
        raise ValueError("need 0 <= ground_tolerance < obstacle_min_height < robot_height")
    origin = np.floor((points[:, :2].min(axis=0) - margin) / resolution) * resolution
    top = points[:, :2].max(axis=0) + margin
    cols, rows = (np.ceil((top - origin) / resolution).astype(np.int64))
    shape = (int(rows), int(cols))

    def cells_with(mask: np.ndarray, at_least: int) -> np.ndarray:
        """Cells holding ``at_least`` of the masked points (counted per point, not per cell:
        a large grid's cells outnumber a map's points)."""
        xy = points[mask, :2]
        col = np.floor((xy[:, 0] - origin[0]) / resolution).astype(np.int64)
        row = np.floor((xy[:, 1] - origin[1]) / resolution).astype(np.int64)
        flat, counts = np.unique(row * shape[1] + col, return_counts=True)
        out = np.zeros(shape, dtype=bool)
        out.flat[flat[counts >= at_least]] = True
        return out

    ground = cells_with(np.abs(height_above) <= ground_tolerance, 1)
    obstacle = cells_with((height_above >= obstacle_min_height) & (height_above <= robot_height), min_obstacle_points)
    radius = int(np.ceil(fill_radius / resolution))
    if radius > 0:
        disk = np.hypot(*np.mgrid[-radius:radius + 1, -radius:radius + 1]) <= radius + 1e-9
        # Padded so that the closing does not erode ground cells at the grid's edge.
        pad = radius + 1
        ground = binary_closing(np.pad(ground, pad), structure=disk)[pad:-pad, pad:-pad]
    cells = np.full(shape, UNKNOWN, dtype=np.int8)
    cells[ground] = FREE
    cells[obstacle] = OCCUPIED
    return OccupancyGrid(origin=origin, resolution=float(resolution), cells=cells)
