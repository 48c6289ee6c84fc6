"""The navigation outputs of `map build`: grid.pgm + grid.yaml (ROS map_server / nav2 map
format) and trunks.csv (docs/export.md)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from slam.grid import FREE, OCCUPIED, OccupancyGrid
from slam.trunks import Trunks

# map_saver's trinary pixels: occupied black, free white (254), unknown 205. Read back with
# p = (255 - pixel) / 255: occupied 1.0 > occupied_thresh; free 0.004 and unknown 0.196, so
# free_thresh must lie between them: 0.196 (ROS 1 map_saver's value) reads 205 as unknown in
# every map_server, also those that do not special-case 205.
PIXEL_OCCUPIED, PIXEL_FREE, PIXEL_UNKNOWN = 0, 254, 205
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196
TRUNK_COLUMNS = ("trunk_id", "x", "y", "radius", "row", "points")


def grid_image(grid: OccupancyGrid) -> np.ndarray:
    """(rows, cols) uint8 pixels, top row first (the grid's highest y)."""
    pixels = np.full(grid.cells.shape, PIXEL_UNKNOWN, dtype=np.uint8)
    pixels[grid.cells == FREE] = PIXEL_FREE
    pixels[grid.cells == OCCUPIED] = PIXEL_OCCUPIED
    return pixels[::-1]


def write_grid(folder: Path, grid: OccupancyGrid, name: str = "grid") -> tuple[Path, Path]:
    """``name.pgm`` (binary P5) and ``name.yaml`` in ``folder``."""
    folder = Path(folder)
    pixels = grid_image(grid)
    rows, cols = pixels.shape
    pgm, meta = folder / f"{name}.pgm", folder / f"{name}.yaml"
    with open(pgm, "wb") as f:
        f.write(f"P5\n# loopmap navigation grid, {grid.resolution} m/cell\n{cols} {rows}\n255\n".encode("ascii"))
        f.write(pixels.tobytes())
    # origin: the map-frame pose of the image's lower-left pixel's corner, yaw 0.
    meta.write_text(
        f"image: {pgm.name}\n"
        f"mode: trinary\n"
        f"resolution: {grid.resolution:g}\n"
        f"origin: [{float(grid.origin[0]):.6f}, {float(grid.origin[1]):.6f}, 0.0]\n"
        f"negate: 0\n"
        f"occupied_thresh: {OCCUPIED_THRESH}\n"
        f"free_thresh: {FREE_THRESH}\n"
    )
    return pgm, meta


def write_trunks(path: Path, trunks: Trunks) -> None:
    """trunks.csv: ``trunk_id,x,y,radius,row,points`` (map frame, m; row -1: in no row),
    ordered by row, then along it."""
    along = trunks.xy @ trunks.row_direction if trunks.row_direction is not None else trunks.xy[:, 1]
    order = np.lexsort((along, np.where(trunks.row < 0, np.iinfo(np.int64).max, trunks.row)))
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(TRUNK_COLUMNS)
        for trunk_id, k in enumerate(order):
            writer.writerow([trunk_id, f"{trunks.xy[k, 0]:.3f}", f"{trunks.xy[k, 1]:.3f}",
                             f"{trunks.radius[k]:.3f}", int(trunks.row[k]), int(trunks.points[k])])
