"""`map export`: LAS/LAZ, PCD and PLY read back with independent readers (laspy, Open3D),
tiles, the CRS of a georeferenced export, ground classes against the simulator's terrain."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import run_map, simulated_map

EXPORT_SCANS = 240


@pytest.fixture(scope="module")
def orchard_map(tmp_path_factory: pytest.TempPathFactory):
    """(simulation, folder): a folder laid out as `map build` writes it (map.ply, config.yaml)
    around a simulated orchard mapped with the exact ground truth."""
    from slam.config import load_config
    from slam.mapping import write_ply

    simulation, points, intensity = simulated_map(
        "orchard", every=4, seed=3, rows=2, row_length=16.0, max_speed=2.0, scans=EXPORT_SCANS
    )
    folder = tmp_path_factory.mktemp("export") / "build"
    folder.mkdir()
    write_ply(folder / "map.ply", points, intensity)
    (folder / "config.yaml").write_text(load_config("orchard").to_yaml())
    return simulation, folder


def _map_cloud(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    from pipelines.export import read_map

    return read_map(folder)


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["las", "laz"])
def test_las_and_laz_read_back_with_laspy(orchard_map, tmp_path: Path, fmt: str) -> None:
    import laspy

    _, folder = orchard_map
    result = run_map("export", str(folder), "--format", fmt, "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    points, intensity = _map_cloud(folder)
    las = laspy.read(tmp_path / f"map.{fmt}")
    assert len(las.points) == len(points)
    assert las.header.point_format.id == 0  # the map stores no per-point time (docs/export.md)
    assert las.header.parse_crs() is None  # not georeferenced: map frame, no CRS
    xyz = np.column_stack([las.x, las.y, las.z])
    np.testing.assert_allclose(xyz, points, atol=0.0006)  # 1 mm LAS scale (float32 map.ply)
    np.testing.assert_allclose(las.header.mins, points.min(axis=0), atol=0.001)
    np.testing.assert_allclose(las.header.maxs, points.max(axis=0), atol=0.001)
    np.testing.assert_array_equal(las.intensity, np.clip(np.round(intensity), 0, 65535).astype(np.uint16))
    classes = np.asarray(las.classification)
    assert set(np.unique(classes)) == {1, 2}
    if fmt == "laz":  # compressed: well below format 0's 20 bytes a point
        assert las.header.are_points_compressed
        assert (tmp_path / "map.laz").stat().st_size < 0.7 * 20 * len(points)


def test_ground_class_follows_the_simulated_terrain(orchard_map, tmp_path: Path) -> None:
    """Class 2 lies on the simulator's terrain (which slopes and swells: a fixed z would not),
    and the trunks' stems are not ground."""
    import laspy

    from pipelines.export import export_map

    simulation, folder = orchard_map
    export_map(folder, "laz", dest=tmp_path)
    las = laspy.read(tmp_path / "map.laz")
    xyz = np.column_stack([las.x, las.y, las.z])
    first = simulation.first_pose_world
    world = xyz @ first[:3, :3].T + first[:3, 3]
    above_terrain = world[:, 2] - simulation.world.terrain.height(world[:, 0], world[:, 1])
    ground = np.asarray(las.classification) == 2
    # The terrain varies by more than the ground tolerance over the map: a fixed z fails.
    assert np.ptp(simulation.world.terrain.height(world[ground, 0], world[ground, 1])) > 0.3
    assert np.median(np.abs(above_terrain[ground])) < 0.05
    assert np.mean(np.abs(above_terrain[ground]) < 0.15) > 0.97
    # Points 0.4-2 m above the true terrain (trunks, canopy, posts) are almost never ground.
    high = (above_terrain > 0.4) & (above_terrain < 2.0)
    assert high.sum() > 1000
    assert ground[high].mean() < 0.02


def test_georeferenced_laz_carries_the_crs(orchard_map, tmp_path: Path) -> None:
    import laspy

    from pipelines.export import Georeference, export_map

    _, folder = orchard_map
    yaw = np.deg2rad(30.0)
    map_to_utm = np.eye(4)
    map_to_utm[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    map_to_utm[:3, 3] = [512345.678, 5123456.789, 245.0]
    export_map(folder, "laz", dest=tmp_path, georeference=Georeference("EPSG:32633", map_to_utm))
    las = laspy.read(tmp_path / "map.laz")
    crs = las.header.parse_crs()
    assert crs is not None and crs.to_epsg() == 32633
    points, _ = _map_cloud(folder)
    expected = points @ map_to_utm[:3, :3].T + map_to_utm[:3, 3]
    np.testing.assert_allclose(np.column_stack([las.x, las.y, las.z]), expected, atol=0.001)


@pytest.mark.slow
def test_georeference_from_the_build_summary(orchard_map, tmp_path: Path) -> None:
    """`map export` takes the build's georeference from summary.json."""
    import shutil

    import laspy

    _, folder = orchard_map
    build = tmp_path / "build"
    shutil.copytree(folder, build)
    matrix = np.eye(4)
    matrix[:3, 3] = [400000.0, 6000000.0, 10.0]
    (build / "summary.json").write_text(json.dumps({"georeference": {"crs": 32632, "map_to_crs": matrix.tolist()}}))
    result = run_map("export", str(build), "--format", "las")
    assert result.returncode == 0, result.stderr
    las = laspy.read(build / "map.las")
    assert las.header.parse_crs().to_epsg() == 32632
    assert las.header.mins[0] > 399000 and las.header.mins[1] > 5999000


@pytest.mark.parametrize("fmt", ["pcd", "ply"])
def test_pcd_and_ply_read_back_with_open3d(orchard_map, tmp_path: Path, fmt: str) -> None:
    import open3d as o3d

    _, folder = orchard_map
    result = run_map("export", str(folder), "--format", fmt, "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    points, intensity = _map_cloud(folder)
    cloud = o3d.io.read_point_cloud(str(tmp_path / f"map.{fmt}"))
    assert len(cloud.points) == len(points)
    np.testing.assert_allclose(np.asarray(cloud.points), points, atol=1e-5)
    tensor = o3d.t.io.read_point_cloud(str(tmp_path / f"map.{fmt}"))
    np.testing.assert_allclose(tensor.point["intensity"].numpy().ravel(), intensity, rtol=1e-6)
    if fmt == "pcd":
        header = (tmp_path / "map.pcd").read_bytes()[:400].split(b"DATA binary\n")[0].decode().splitlines()
        assert "VERSION 0.7" in header and "FIELDS x y z intensity" in header
        assert f"POINTS {len(points)}" in header and f"WIDTH {len(points)}" in header and "HEIGHT 1" in header
        header_bytes = len("\n".join(header)) + len("\nDATA binary\n")
        assert (tmp_path / "map.pcd").stat().st_size == header_bytes + 16 * len(points)  # 4 float32 a point


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["laz", "pcd"])
def test_tiles_cover_every_point_exactly_once(orchard_map, tmp_path: Path, fmt: str) -> None:
    import laspy
    import open3d as o3d

    from pipelines.export import export_map

    _, folder = orchard_map
    result = run_map("export", str(folder), "--format", fmt, "--tile", "8", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    points, _ = _map_cloud(folder)
    manifest = json.loads((tmp_path / f"tiles_{fmt}" / "tiles.json").read_text())
    assert manifest["tile_size_m"] == 8.0 and manifest["points"] == len(points)
    assert len(manifest["tiles"]) > 4
    gathered = []
    for tile in manifest["tiles"]:
        path = tmp_path / f"tiles_{fmt}" / tile["file"]
        if fmt == "laz":
            las = laspy.read(path)
            xyz = np.column_stack([las.x, las.y, las.z])
        else:
            xyz = np.asarray(o3d.io.read_point_cloud(str(path)).points)
        assert len(xyz) == tile["points"] > 0
        x0, y0, x1, y1 = tile["square"]
        assert x1 - x0 == 8.0 and y1 - y0 == 8.0
        assert (xyz[:, 0] >= x0 - 0.001).all() and (xyz[:, 0] < x1 + 0.001).all()
        assert (xyz[:, 1] >= y0 - 0.001).all() and (xyz[:, 1] < y1 + 0.001).all()
        np.testing.assert_allclose(xyz.min(axis=0), tile["min"], atol=0.001)
        gathered.append(xyz)
    gathered = np.concatenate(gathered)
    assert len(gathered) == len(points)
    key = lambda p: np.round(p * 1000).astype(np.int64)  # noqa: E731
    np.testing.assert_array_equal(np.unique(key(gathered), axis=0), np.unique(key(points), axis=0))
    # A second export with larger tiles replaces the whole set: no stale tile stays.
    export_map(folder, fmt, tile=100.0, dest=tmp_path)
    files = sorted(p.name for p in (tmp_path / f"tiles_{fmt}").iterdir())
    manifest = json.loads((tmp_path / f"tiles_{fmt}" / "tiles.json").read_text())
    assert files == sorted([t["file"] for t in manifest["tiles"]] + ["tiles.json"])
    assert sum(t["points"] for t in manifest["tiles"]) == len(points)


def test_build_config_selects_exports(orchard_map, tmp_path: Path) -> None:
    """`mapping.export` / `mapping.export_tile`: what `map build` writes beside map.ply."""
    import laspy

    from pipelines.export import write_map_products
    from slam.config import load_config

    _, folder = orchard_map
    points, intensity = _map_cloud(folder)
    config = load_config("orchard", {"mapping": {"export": ["laz", "pcd"]}})
    products = write_map_products(tmp_path, points, intensity, config)
    assert products["export"] == ["laz", "pcd"]
    assert len(laspy.read(tmp_path / "map.laz").points) == len(points)
    assert all((tmp_path / name).is_file() for name in ("map.pcd", "grid.pgm", "grid.yaml", "trunks.csv"))
    tiled = tmp_path / "tiled"
    tiled.mkdir()
    tiled_config = load_config("orchard", {"mapping": {"export": ["las"], "export_tile": 20}})
    write_map_products(tiled, points, intensity, tiled_config)
    assert (tiled / "tiles_las" / "tiles.json").is_file() and not (tiled / "map.las").exists()
    assert not list(tmp_path.glob(".*tmp*")) and not list(tiled.glob(".*tmp*"))


def test_bad_export_input_is_one_line_and_exit_2(orchard_map, tmp_path: Path) -> None:
    _, folder = orchard_map
    cases = [
        (str(tmp_path / "missing"), "laz", []),
        (str(tmp_path), "laz", []),  # a folder without map.ply
        (str(folder), "xyz", []),
        (str(folder), "laz", ["--tile", "0"]),
        (str(folder), "laz", ["--tile", "-5"]),
        (str(folder), "ply", []),  # would overwrite map.ply itself
    ]
    for path, fmt, extra in cases:
        result = run_map("export", path, "--format", fmt, *extra)
        assert result.returncode == 2, (path, fmt, extra, result.stderr)
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert sorted(p.name for p in folder.iterdir()) == ["config.yaml", "map.ply"]


@pytest.mark.slow
def test_export_of_a_map_build(orchard_build, tmp_path: Path) -> None:
    """`map export` on what `map build` wrote: its config.yaml loads back, every point of
    map.ply is exported, ground and other classes both present."""
    import laspy

    _, out = orchard_build
    result = run_map("export", str(out), "--format", "laz", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    points, _ = _map_cloud(out)
    las = laspy.read(tmp_path / "map.laz")
    assert len(las.points) == len(points)
    np.testing.assert_allclose(las.header.mins, points.min(axis=0), atol=0.001)
    classes = np.bincount(np.asarray(las.classification), minlength=3)
    assert classes[1] > 0.1 * len(points) and classes[2] > 0.3 * len(points)
