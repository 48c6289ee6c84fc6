"""`map export` and the map products of `map build`: the map as LAS/LAZ, PCD or PLY (one file
or square tiles), the navigation grid and the orchard's trunks (docs/export.md).

Every file is written to a temporary path beside its target and renamed into place (a tile
set as one folder), so an interrupted export leaves the previous one or nothing.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from slam.errors import InputError

if TYPE_CHECKING:
    import pyproj

    from slam.config import GridConfig, LoopmapConfig

FORMATS = ("laz", "las", "pcd", "ply")
CLASS_OTHER, CLASS_GROUND = 1, 2  # ASPRS LAS classes: unclassified, ground
LAS_SCALE = 0.001  # m: LAS stores integer coordinates; 1 mm is below any LiDAR's noise


@dataclass(frozen=True)
class Georeference:
    """Where the map frame lies in a coordinate reference system.

    ``crs``: anything ``pyproj.CRS.from_user_input`` reads (``"EPSG:32633"``, an EPSG integer,
    WKT); ``map_to_crs``: the 4x4 rigid transform from map-frame coordinates to the CRS's
    (easting, northing, up), e.g. the ENU frame's origin in UTM. A build stores it in
    summary.json as ``{"georeference": {"crs": ..., "map_to_crs": [[...] x4]}}``; without
    one, exports stay in the map frame with no CRS.
    """

    crs: str | int
    map_to_crs: np.ndarray

    def pyproj_crs(self) -> pyproj.CRS:
        import pyproj

        try:
            return pyproj.CRS.from_user_input(self.crs)
        except pyproj.exceptions.CRSError as exc:
            raise InputError(f"georeference: unknown CRS {self.crs!r}: {exc}".replace("\n", " ")) from None

    def to_json(self) -> dict:
        return {"crs": self.crs, "map_to_crs": np.asarray(self.map_to_crs, dtype=float).tolist()}

    @staticmethod
    def from_json(data: dict) -> Georeference:
        try:
            matrix = np.asarray(data.get("map_to_crs", np.eye(4)), dtype=np.float64)
            crs = data["crs"]
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            raise InputError(f"georeference: malformed ({exc})") from None
        if matrix.shape != (4, 4):
            raise InputError("georeference: map_to_crs must be a 4x4 matrix")
        return Georeference(crs=crs, map_to_crs=matrix)


# -- reading a build's map ---------------------------------------------------------------------
def read_map(out_dir: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(points (N,3) float64, intensity (N,) float32 or None) of ``out_dir/map.ply``."""
    path = Path(out_dir) / "map.ply"
    if not Path(out_dir).is_dir():
        raise InputError(f"not a `map build` output folder: {out_dir}")
    if not path.is_file():
        raise InputError(f"no map.ply in {out_dir}: give a `map build` output folder")
    import open3d as o3d

    cloud = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in cloud.point or len(cloud.point.positions) == 0:
        raise InputError(f"{path} holds no points")
    points = cloud.point.positions.numpy().astype(np.float64)
    intensity = cloud.point["intensity"].numpy().reshape(-1).astype(np.float32) if "intensity" in cloud.point else None
    return points, intensity


def read_georeference(out_dir: Path) -> Georeference | None:
    """The build's georeference (summary.json ``georeference``), None when it has none."""
    summary = Path(out_dir) / "summary.json"
    if not summary.is_file():
        return None
    try:
        data = json.loads(summary.read_text()).get("georeference")
    except (json.JSONDecodeError, AttributeError):
        raise InputError(f"{summary} is not a JSON object") from None
    return Georeference.from_json(data) if data else None


def build_config(out_dir: Path) -> LoopmapConfig:
    """The configuration a build ran with (its config.yaml), the defaults when it has none."""
    from slam.config import load_config

    path = Path(out_dir) / "config.yaml"
    return load_config(path) if path.is_file() else load_config()


# -- ground classification ---------------------------------------------------------------------
def height_above_ground(points: np.ndarray, grid: GridConfig) -> np.ndarray:
    """Each point's height above the ground fitted to the map (slam.ground)."""
    from slam.ground import fit_ground

    return fit_ground(points, cell=grid.ground_cell).height_above(points)


def classification(height_above: np.ndarray, grid: GridConfig) -> np.ndarray:
    """(N,) uint8 ASPRS class: 2 ground (within ``ground_tolerance`` of the fitted ground), 1 other."""
    from slam.ground import ground_mask

    return np.where(ground_mask(height_above, grid.ground_tolerance), CLASS_GROUND, CLASS_OTHER).astype(np.uint8)


# -- one cloud in one format -------------------------------------------------------------------
def write_cloud(
    path: Path,
    fmt: str,
    points: np.ndarray,
    intensity: np.ndarray | None,
    classes: np.ndarray | None = None,
    gps_time: np.ndarray | None = None,
    crs=None,
) -> None:
    """Write ``points`` (already in the output frame) as ``fmt``.

    LAS/LAZ: LAS 1.4, point format 0 (x y z intensity classification) or 6 when a per-point
    ``gps_time`` is given; ``crs`` (a pyproj CRS) as a WKT VLR. PCD: binary, float32 ``x y
    z intensity`` (PCL's PointXYZI). PLY: binary, float32 ``x y z intensity`` (as map.ply).
    PCD and PLY take no CRS: float32 holds a UTM northing to half a metre only, and PCL's
    point types read no double coordinates.
    """
    from slam.mapping import write_ply

    if fmt in ("las", "laz"):
        _write_las(path, fmt, points, intensity, classes, gps_time, crs)
    elif fmt in ("pcd", "ply"):
        if crs is not None:
            raise ValueError(f"{fmt} files are written in the map frame: no CRS")
        (_write_pcd if fmt == "pcd" else write_ply)(path, points, intensity)
    else:
        raise InputError(f"unknown export format {fmt!r}: expected one of {', '.join(FORMATS)}")


def _write_las(path, fmt, points, intensity, classes, gps_time, crs) -> None:
    import laspy

    header = laspy.LasHeader(point_format=6 if gps_time is not None else 0, version="1.4")
    low = points.min(axis=0) if len(points) else np.zeros(3)
    header.offsets = np.floor(low)
    header.scales = np.full(3, LAS_SCALE)
    if crs is not None:
        # WKT (not GeoTIFF keys): LAS 1.4's way, and it holds any CRS, not only EPSG ones.
        header.add_crs(crs, keep_compatibility=False)
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    if intensity is not None:
        # LAS intensity is uint16; the drivers' scales (0-255, 16-bit) fit it as they are.
        las.intensity = np.clip(np.round(intensity), 0, 65535).astype(np.uint16)
    if classes is not None:
        las.classification = classes
    if gps_time is not None:
        las.gps_time = gps_time
    if fmt == "laz":
        las.write(str(path), do_compress=True, laz_backend=laspy.LazBackend.Lazrs)
    else:
        las.write(str(path), do_compress=False)


def _write_pcd(path: Path, points: np.ndarray, intensity: np.ndarray | None) -> None:
    """Binary PCD v0.7 as PCL reads it: one unorganized row, little-endian float32 fields
    packed per point."""
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    data = np.empty(len(points), dtype=dtype)
    data["x"], data["y"], data["z"] = points[:, 0], points[:, 1], points[:, 2]
    data["intensity"] = intensity if intensity is not None else 0.0
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        "FIELDS x y z intensity\n"
        "SIZE 4 4 4 4\n"
        "TYPE F F F F\n"
        "COUNT 1 1 1 1\n"
        f"WIDTH {len(points)}\n"
        "HEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {len(points)}\n"
        "DATA binary\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(data.tobytes())


def _replace_file(path: Path, write) -> None:
    """``write(temp_path)`` then rename it to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, temp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write(Path(temp))
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise


# -- a whole export ------------------------------------------------------------------------------
def check_export_options(fmt: str, tile: float | None) -> None:
    if fmt not in FORMATS:
        raise InputError(f"unknown export format {fmt!r}: expected one of {', '.join(FORMATS)}")
    if tile is not None and not (np.isfinite(tile) and tile > 0):
        raise InputError(f"bad tile size {tile}: give a positive size in metres")


def write_export(
    dest: Path,
    fmt: str,
    points: np.ndarray,
    intensity: np.ndarray | None,
    classes: np.ndarray,
    tile: float | None = None,
    georeference: Georeference | None = None,
) -> list[Path]:
    """``dest/map.<fmt>``, or with ``tile`` the folder ``dest/tiles_<fmt>/`` of square tiles
    ``tile_<i>_<j>.<fmt>`` (tile i, j covers [i*tile, (i+1)*tile) x [j*tile, (j+1)*tile) of the
    output frame) with ``tiles.json`` listing each tile's square, point bounds and count.
    Returns the files written. ``points`` are map-frame; LAS/LAZ with a georeference are
    moved into its CRS (PCD and PLY stay in the map frame, see ``write_cloud``)."""
    from pipelines.output import staged_output_dir
    from slam.geometry import transform_points

    check_export_options(fmt, tile)
    crs = None
    if georeference is not None and fmt in ("las", "laz"):
        crs = georeference.pyproj_crs()
        points = transform_points(georeference.map_to_crs, points)
    dest = Path(dest)
    if tile is None:
        target = dest / f"map.{fmt}"
        _replace_file(target, lambda temp: write_cloud(temp, fmt, points, intensity, classes, crs=crs))
        return [target]
    index = np.floor(points[:, :2] / tile).astype(np.int64)
    keys, inverse = np.unique(index, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(inverse, kind="stable")
    starts = np.searchsorted(inverse[order], np.arange(len(keys)))
    folder = dest / f"tiles_{fmt}"
    manifest = {
        "format": fmt, "tile_size_m": float(tile), "points": int(len(points)),
        "frame": "crs" if crs is not None else "map",
        "crs": crs.to_string() if crs is not None else None,
        "georeference": georeference.to_json() if georeference is not None else None,
        "tiles": [],
    }
    # The whole tile set is replaced at once: a stale tile of an earlier export never mixes in.
    with staged_output_dir(folder, force=True) as staging:
        for (i, j), members in zip(keys, np.split(order, starts[1:])):
            name = f"tile_{i}_{j}.{fmt}"
            chunk = points[members]
            write_cloud(staging / name, fmt, chunk, None if intensity is None else intensity[members],
                        classes[members], crs=crs)
            manifest["tiles"].append({
                "file": name, "i": int(i), "j": int(j),
                "square": [float(i * tile), float(j * tile), float((i + 1) * tile), float((j + 1) * tile)],
                "min": chunk.min(axis=0).tolist(), "max": chunk.max(axis=0).tolist(),
                "points": int(len(members)),
            })
        (staging / "tiles.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return [folder / t["file"] for t in manifest["tiles"]] + [folder / "tiles.json"]


def export_map(
    out_dir: Path, fmt: str, tile: float | None = None, dest: Path | None = None,
    georeference: Georeference | None = None,
) -> list[Path]:
    """`map export`: the map of a `map build` folder as ``fmt`` (see ``write_export``), in
    ``dest`` (default: ``out_dir``). The georeference defaults to the build's own; ground
    classes come from the ground fitted with the build's grid settings."""
    check_export_options(fmt, tile)
    out_dir = Path(out_dir)
    dest = Path(dest) if dest is not None else out_dir
    if fmt == "ply" and tile is None and dest.absolute() == out_dir.absolute():
        raise InputError(f"{out_dir}/map.ply is the map itself: give --out DIR (or --tile) to export PLY")
    points, intensity = read_map(out_dir)
    config = build_config(out_dir)
    if georeference is None:
        georeference = read_georeference(out_dir)
    classes = classification(height_above_ground(points, config.grid), config.grid)
    return write_export(dest, fmt, points, intensity, classes, tile=tile, georeference=georeference)


# -- the products of `map build` -----------------------------------------------------------------
def write_map_products(
    staging: Path,
    points: np.ndarray,
    intensity: np.ndarray | None,
    config: LoopmapConfig,
    georeference: Georeference | None = None,
) -> dict:
    """What `map build` writes beside map.ply: grid.pgm + grid.yaml (``grid.enabled``),
    trunks.csv (``grid.trunks``) and the exports of ``mapping.export``. Returns counts for
    the summary. Nothing when the map is empty."""
    from pipelines.navigation import write_grid, write_trunks

    if len(points) == 0:
        return {}
    grid = config.grid
    height = height_above_ground(points, grid)
    products: dict = {}
    if grid.enabled:
        from slam.grid import occupancy_grid

        occupancy = occupancy_grid(
            points, height, resolution=grid.resolution, ground_tolerance=grid.ground_tolerance,
            obstacle_min_height=grid.obstacle_min_height, robot_height=grid.robot_height,
            fill_radius=grid.fill_radius,
        )
        write_grid(staging, occupancy)
        products["grid"] = occupancy.counts()
    if grid.trunks:
        from slam.trunks import detect_trunks

        trunks = detect_trunks(points, height, band=tuple(grid.trunk_band))
        write_trunks(staging / "trunks.csv", trunks)
        products["trunks"] = {"trunks": len(trunks), "rows": int(trunks.row.max() + 1) if len(trunks) else 0}
    if config.mapping.export:
        classes = classification(height, grid)
        for fmt in config.mapping.export:
            write_export(staging, fmt, points, intensity, classes, tile=config.mapping.export_tile,
                         georeference=georeference)
        products["export"] = list(config.mapping.export)
    return products
