"""The navigation grid (grid.pgm + grid.yaml) and trunks.csv against the simulator's truth:
trunks and free aisles of an orchard mapped by `map build`, walls and corridors of an office
floor, an orchard on a hillside."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import simulated_map


# -- reading the outputs back, as a map_server does ---------------------------------------------
class PgmGrid:
    """grid.yaml + grid.pgm read with Pillow, cells looked up by map-frame (x, y)."""

    def __init__(self, yaml_path: Path) -> None:
        from PIL import Image

        self.meta = yaml.safe_load(yaml_path.read_text())
        self.pixels = np.array(Image.open(yaml_path.parent / self.meta["image"]))
        occupancy = (255.0 - self.pixels) / 255.0  # negate: 0
        self.state = np.full(self.pixels.shape, -1, dtype=np.int8)
        self.state[occupancy > self.meta["occupied_thresh"]] = 100
        self.state[occupancy < self.meta["free_thresh"]] = 0

    def at(self, xy: np.ndarray, radius: int = 0) -> np.ndarray:
        """(N, (2r+1)^2) states of the cells around each (x, y); -1 outside the image."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        resolution, (ox, oy, _) = self.meta["resolution"], self.meta["origin"]
        col = np.floor((xy[:, 0] - ox) / resolution).astype(np.int64)
        row = self.pixels.shape[0] - 1 - np.floor((xy[:, 1] - oy) / resolution).astype(np.int64)
        offsets = np.arange(-radius, radius + 1)
        rows = row[:, None, None] + offsets[None, :, None]
        cols = col[:, None, None] + offsets[None, None, :]
        rows, cols = np.broadcast_arrays(rows, cols)
        inside = (rows >= 0) & (rows < self.pixels.shape[0]) & (cols >= 0) & (cols < self.pixels.shape[1])
        out = np.full(rows.shape, -1, dtype=np.int8)
        out[inside] = self.state[rows[inside], cols[inside]]
        return out.reshape(len(xy), -1)


def _to_map(world_points: np.ndarray, first_scan_world_pose: np.ndarray) -> np.ndarray:
    inverse = np.linalg.inv(first_scan_world_pose)
    return world_points @ inverse[:3, :3].T + inverse[:3, 3]


def _true_trunks(world) -> tuple[np.ndarray, np.ndarray]:
    """(world x, y, z at 0.5 m above the ground) of every trunk in the mesh, and its row
    (trees stand in rows at x = row * row_spacing)."""
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    from slam.simulator.world import TRUNK

    corners = world.submesh([TRUNK])
    centres = corners.mean(axis=1)
    pairs = cKDTree(centres[:, :2]).query_pairs(0.3, output_type="ndarray")
    from scipy.sparse import coo_matrix

    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(centres),) * 2)
    _, label = connected_components(graph, directed=False)
    xy = np.array([centres[label == k, :2].mean(axis=0) for k in range(label.max() + 1)])
    z = world.terrain.height(xy[:, 0], xy[:, 1]) + 0.5
    rows = np.round(xy[:, 0] / world.layout.row_spacing).astype(np.int64)
    return np.column_stack([xy, z]), rows


def _read_trunks(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and list(rows[0]) == ["trunk_id", "x", "y", "radius", "row", "points"]
    return {key: np.array([float(r[key]) for r in rows]) for key in rows[0]}


def _trunks_near_path(trunks_map: np.ndarray, path_xy: np.ndarray, distance: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    return cKDTree(path_xy).query(trunks_map[:, :2])[0] <= distance


# -- an orchard mapped by `map build` -----------------------------------------------------------
@pytest.fixture(scope="module")
def orchard_truth(orchard_build):
    """(build folder, trunks in the map frame, their rows, the driven path in the map frame,
    the simulated world, the first scan's world pose)."""
    from slam.simulator import build_world
    from slam.trajectory import read_tum

    sim, out = orchard_build
    meta = json.loads((sim / "world.json").read_text())
    world = build_world("orchard", season=meta["season"], seed=meta["seed"], layout=meta["layout"])
    trunks_world, rows = _true_trunks(world)
    first = np.array(meta["first_scan_world_pose"])
    _, gt_poses = read_tum(sim / "ground_truth.tum")
    return out, _to_map(trunks_world, first), rows, gt_poses[:, :2, 3], world, first


@pytest.mark.slow
def test_orchard_grid_is_a_nav2_map(orchard_truth) -> None:
    out = orchard_truth[0]
    meta = yaml.safe_load((out / "grid.yaml").read_text())
    assert meta["image"] == "grid.pgm" and meta["mode"] == "trinary" and meta["negate"] == 0
    assert meta["resolution"] == 0.1 and len(meta["origin"]) == 3
    assert 0 < meta["free_thresh"] < meta["occupied_thresh"] < 1
    header = (out / "grid.pgm").read_bytes()[:2]
    assert header == b"P5"
    grid = PgmGrid(out / "grid.yaml")
    # Every pixel is one of the three trinary values, and 205 reads as unknown.
    assert set(np.unique(grid.pixels)) <= {0, 205, 254}
    assert set(np.unique(grid.state[grid.pixels == 205])) == {-1}
    counts = {v: int((grid.state == v).sum()) for v in (-1, 0, 100)}
    assert counts[0] > 10 * counts[100] > 0


@pytest.mark.slow
def test_orchard_grid_puts_trunks_and_free_aisles_where_the_simulator_did(orchard_truth) -> None:
    out, trunks, rows, path_xy, world, first = orchard_truth
    grid = PgmGrid(out / "grid.yaml")
    near = _trunks_near_path(trunks, path_xy, 4.0)
    assert near.sum() >= 0.9 * len(trunks)
    # A trunk: an occupied cell within 0.2 m of where the simulator planted it (the canopy and
    # the weed strip are obstacles along the row too; the aisle checks below bound them).
    trunk_hit = (grid.at(trunks[near, :2], radius=2) == 100).any(axis=1)
    assert trunk_hit.mean() >= 0.9, trunk_hit.mean()
    # The aisle between the rows, along its centre line (away from the headland turns): free.
    spacing, length = world.layout.row_spacing, world.layout.row_length
    y = np.arange(1.0, length - 1.0, 0.1)
    aisle = np.column_stack([np.full_like(y, 0.5 * spacing), y])
    aisle_map = _to_map(np.column_stack([aisle, world.terrain.height(aisle[:, 0], aisle[:, 1]) + 0.5]), first)[:, :2]
    states = grid.at(aisle_map)[:, 0]
    assert (states == 0).mean() >= 0.9, np.unique(states, return_counts=True)
    # A 1.2 m wide band down the aisle's middle holds (almost) no obstacle.
    band = np.concatenate([aisle + [dx, 0.0] for dx in np.arange(-0.6, 0.61, 0.1)])
    band_map = _to_map(np.column_stack([band, world.terrain.height(band[:, 0], band[:, 1]) + 0.5]), first)[:, :2]
    assert (grid.at(band_map)[:, 0] == 100).mean() < 0.02
    # Where the robot drove is free.
    assert (grid.at(path_xy)[:, 0] == 0).mean() >= 0.95


@pytest.mark.slow
def test_orchard_trunks_csv_finds_the_trees_and_their_rows(orchard_truth) -> None:
    from scipy.spatial import cKDTree

    out, trunks, rows, path_xy, _, _ = orchard_truth
    found = _read_trunks(out / "trunks.csv")
    detected = np.column_stack([found["x"], found["y"]])
    near = _trunks_near_path(trunks, path_xy, 4.0)
    distance, nearest = cKDTree(detected).query(trunks[near, :2])
    matched = distance <= 0.3
    assert matched.mean() >= 0.9, matched.mean()
    assert np.median(distance[matched]) < 0.1
    # Row assignment: each simulated row's trunks share one detected row, and rows differ.
    labels = found["row"][nearest[matched]].astype(int)
    true_rows = rows[near][matched]
    dominant = {}
    for row in np.unique(true_rows):
        values, counts = np.unique(labels[true_rows == row], return_counts=True)
        assert values[np.argmax(counts)] >= 0
        assert counts.max() >= 0.9 * counts.sum(), (row, values, counts)
        dominant[row] = values[np.argmax(counts)]
    assert len(set(dominant.values())) == len(dominant)


# -- an office floor mapped with the exact ground truth ------------------------------------------
@pytest.fixture(scope="module")
def indoor_grid(tmp_path_factory: pytest.TempPathFactory):
    from pipelines.export import write_map_products
    from slam.config import load_config

    config = load_config("indoor")
    simulation, points, intensity = simulated_map(
        "indoor", every=3, voxel_size=config.mapping.voxel_size, seed=3, scans=300
    )
    folder = tmp_path_factory.mktemp("indoor_grid")
    write_map_products(folder, points, intensity, config)
    return simulation, folder


def test_indoor_grid_walls_and_corridor(indoor_grid) -> None:
    import open3d as o3d

    from slam.simulator.world import GLASS

    simulation, folder = indoor_grid
    grid = PgmGrid(folder / "grid.yaml")
    assert not (folder / "trunks.csv").exists()  # trunks are the orchard preset's
    first = simulation.first_pose_world
    poses = simulation.world_poses[::5]
    # Rays to both sides from the sensor, level: the walls (and what stands by them) they hit
    # must be occupied cells, within one cell.
    origins, directions = [], []
    for pose in poses:
        left = pose[:3, 1] * [1, 1, 0]
        left /= np.linalg.norm(left)
        for side in (left, -left):
            origins.append(pose[:3, 3])
            directions.append(side)
    rays = np.hstack([np.array(origins), np.array(directions)]).astype(np.float32)
    hit = simulation.world.raycasting_scene().cast_rays(o3d.core.Tensor(rays))
    distance = hit["t_hit"].numpy()
    wall = np.isfinite(distance) & (distance < 6.0)
    material = np.full(len(distance), GLASS)
    material[wall] = simulation.world.triangle_material[hit["primitive_ids"].numpy()[wall]]
    wall &= material != GLASS  # the laser mostly passes glass: the surface behind answers
    assert wall.sum() > 50
    points = np.array(origins)[wall] + np.array(directions)[wall] * distance[wall, None]
    wall_map = _to_map(points, first)[:, :2]
    occupied = (grid.at(wall_map, radius=1) == 100).any(axis=1)
    assert occupied.mean() >= 0.9, occupied.mean()
    # The corridor where the robot drove is free.
    path = _to_map(poses[:, :3, 3], first)[:, :2]
    assert (grid.at(path)[:, 0] == 0).mean() >= 0.95
    # No phantom obstacles: an occupied cell has a world surface within reach at some height
    # of the robot's band (cell half-diagonal + the map voxel + noise).
    state = grid.state
    rows, cols = np.nonzero(state == 100)
    resolution, (ox, oy, _) = grid.meta["resolution"], grid.meta["origin"]
    centres = np.column_stack([ox + (cols + 0.5) * resolution, oy + (state.shape[0] - 1 - rows + 0.5) * resolution])
    probes = []
    for height in (0.3, 0.6, 0.9, 1.2):
        in_world = np.column_stack([centres, np.zeros(len(centres))]) @ first[:3, :3].T + first[:3, 3]
        in_world[:, 2] = simulation.world.terrain.height(in_world[:, 0], in_world[:, 1]) + height
        probes.append(in_world)
    scene = simulation.world.raycasting_scene()
    nearest = np.min([scene.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy() for p in probes], axis=0)
    assert np.mean(nearest < 0.2) >= 0.95, np.mean(nearest < 0.2)


# -- an orchard on a hillside: the ground band follows the slope -----------------------------------
def test_grid_on_a_hillside_follows_the_ground(tmp_path: Path) -> None:
    from pipelines.export import write_map_products
    from slam.config import load_config

    simulation, points, intensity = simulated_map(
        "orchard", every=4, seed=5, rows=2, row_length=16.0, max_speed=2.0, scans=240, slope=8.0, slope_azimuth=90.0
    )
    write_map_products(tmp_path, points, intensity, load_config("orchard"))
    grid = PgmGrid(tmp_path / "grid.yaml")
    first = simulation.first_pose_world
    world = simulation.world
    # The aisle centre line, as far as the 240 scans drove it.
    y = np.arange(1.0, world.layout.row_length - 1.0, 0.1)
    aisle = np.column_stack([np.full_like(y, 0.5 * world.layout.row_spacing), y])
    aisle_3d = np.column_stack([aisle, world.terrain.height(aisle[:, 0], aisle[:, 1])])
    aisle_map = _to_map(aisle_3d, first)
    seen = grid.at(aisle_map[:, :2])[:, 0] != -1
    assert seen.mean() > 0.8
    # The aisle's ground changes height in the map frame by more than the robot's obstacle
    # band: a fixed-z split would call one end obstacle or the other end ground.
    assert np.ptp(aisle_map[seen, 2]) > 0.5
    assert (grid.at(aisle_map[seen, :2])[:, 0] == 0).mean() >= 0.9
    trunks, _ = _true_trunks(world)
    trunks_map = _to_map(trunks, first)
    path = _to_map(simulation.world_poses[:, :3, 3], first)[:, :2]
    near = _trunks_near_path(trunks_map, path, 3.0)
    assert near.sum() >= 8
    assert (grid.at(trunks_map[near, :2], radius=2) == 100).any(axis=1).mean() >= 0.9
