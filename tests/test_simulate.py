"""The simulator: determinism, bag contents, ground-truth consistency, seasons, routes, errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from conftest import run_map

from pipelines.simulate import run_simulate
from slam.errors import LoopmapError
from slam.simulator.scenario import RANDOM_CHOICES, RANDOM_RANGES
from slam.simulator.session import Simulation, SimulationConfig
from slam.simulator.world import (
    CANOPY_MATERIALS,
    FRUIT,
    LEAF,
    MATERIAL_IDS,
    POST,
    TRUNK,
    WIRE,
    build_world,
)
from slam.trajectory import read_tum

SMALL_ORCHARD = {"rows": 3, "row_length": 20.0}
PERIOD = 0.1


@pytest.fixture(scope="module")
def small_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    """The same small orchard session written twice."""
    root = tmp_path_factory.mktemp("sim")
    summaries = [
        run_simulate("orchard", root / name, seed=11, scans=40, progress=False, **SMALL_ORCHARD) for name in "ab"
    ]
    return root / "a", root / "b", summaries[0]


def _deskewed_in_map(points: np.ndarray, times: np.ndarray, poses: np.ndarray, k: int) -> np.ndarray:
    """Points of scan k into the map frame, each at its own time (GT interpolated k -> k+1)."""
    fraction = np.asarray(times, dtype=np.float64) / PERIOD
    rotations = Slerp([0.0, 1.0], Rotation.from_matrix(poses[k : k + 2, :3, :3]))(fraction).as_matrix()
    positions = poses[k, :3, 3] * (1 - fraction[:, None]) + poses[k + 1, :3, 3] * fraction[:, None]
    return np.einsum("nij,nj->ni", rotations, points) + positions


def test_same_arguments_give_identical_output(small_runs: tuple[Path, Path, dict]) -> None:
    a, b, summary = small_runs
    assert summary["scans"] == 40
    for name in ("bag/bag.mcap", "bag/metadata.yaml", "ground_truth.tum", "world.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert not [p for p in a.parent.iterdir() if p.name.startswith(".")], "staging folders left behind"


def test_output_layout_and_world_json(small_runs: tuple[Path, Path, dict]) -> None:
    a, _, summary = small_runs
    world = json.loads((a / "world.json").read_text())
    assert world["seed"] == 11 and world["world"] == "orchard" and world["season"] == "summer"
    assert world["layout"]["rows"] == 3 and world["sensor"]["name"] == "vlp16"
    assert world["scans"] == 40 and world["topics"] == {"points": "/points", "ground_truth": "/ground_truth"}
    first = np.array(world["first_scan_world_pose"])
    assert first.shape == (4, 4) and np.allclose(first[:3, :3] @ first[:3, :3].T, np.eye(3))
    assert 0.9 < first[2, 3] - world_height(world, first) < 1.1  # sensor ~1 m above the ground
    stamps, poses = read_tum(a / "ground_truth.tum")
    assert len(stamps) == 40 and np.allclose(poses[0], np.eye(4))
    assert np.allclose(np.diff(stamps), 1e8, atol=1e3)
    assert summary["path_length_m"] > 1.0


def world_height(world: dict, pose: np.ndarray) -> float:
    terrain = world["terrain"]
    x, y = pose[0, 3], pose[1, 3]
    z = terrain["slope"][0] * x + terrain["slope"][1] * y
    for a, (kx, ky), phi in zip(terrain["amplitudes"], terrain["wavevectors"], terrain["phases"]):
        z += a * np.sin(kx * x + ky * y + phi)
    return z


def test_bag_reads_back_with_all_fields(small_runs: tuple[Path, Path, dict]) -> None:
    from slam.io import open_source

    a, _, _ = small_runs
    source = open_source(a / "bag")
    assert source.info.topic == "/points"
    assert set(source.info.fields) >= {"x", "y", "z", "intensity", "ring", "time"}
    scans = list(source)
    assert len(scans) == 40
    stamps, _ = read_tum(a / "ground_truth.tum")
    simulation = Simulation(SimulationConfig.from_options("orchard", seed=11, scans=40, **SMALL_ORCHARD))
    for k in (0, 25):
        scan, expected = scans[k], simulation.scan(k)
        assert abs(scan.stamp_ns - stamps[k]) < 1000 and scan.stamp_ns == expected.stamp_ns
        assert len(scan.points) == len(expected.points) > 10_000
        assert np.allclose(scan.points, expected.points, atol=1e-5)
        assert np.array_equal(scan.ring, expected.ring) and scan.ring.max() == 15
        assert np.allclose(scan.time, expected.time, atol=1e-7)
        assert 0.0 <= scan.time.min() and scan.time.max() < PERIOD
        assert np.all(np.diff(scan.time) >= 0)  # Velodyne order: column by column
        assert np.array_equal(scan.intensity, expected.intensity) and scan.intensity.max() > 20


def test_truncated_run_is_a_prefix_of_the_longer_one(small_runs: tuple[Path, Path, dict], tmp_path: Path) -> None:
    a, _, _ = small_runs
    run_simulate("orchard", tmp_path / "short", seed=11, scans=15, progress=False, gt_topic=None, **SMALL_ORCHARD)
    short_text = (tmp_path / "short" / "ground_truth.tum").read_text().splitlines()
    assert short_text == (a / "ground_truth.tum").read_text().splitlines()[:16]


@pytest.mark.parametrize("stretch", ["straight", "turn"])  # down the first aisle; a headland U-turn
def test_ground_truth_agrees_with_the_scans_icp(stretch: str) -> None:
    """Scan k+1 placed by GT onto scans k-2..k placed by GT: point-to-plane ICP barely moves it.

    Points are deskewed with GT interpolated to each point's time, as a real pipeline would: the
    simulated sweeps carry the motion distortion of a driver.  The dense OS1-64 keeps ICP's own
    bias (sparse 16-beam ground rings give poor normals) below what this test must resolve; GT
    timing and frames are the same for every sensor, and the VLP-16 geometry is checked exactly
    against the mesh in the next test.
    """
    import open3d as o3d

    simulation = Simulation(SimulationConfig.from_options("orchard", seed=11, scans=400, sensor="os1-64", **SMALL_ORCHARD))
    _, poses = simulation.ground_truth()
    steps = np.linalg.inv(poses[:-1]) @ poses[1:]
    speed = np.linalg.norm(steps[:, :3, 3], axis=1) / PERIOD
    yaw_rate = Rotation.from_matrix(steps[:, :3, :3]).magnitude() / PERIOD
    wanted = (yaw_rate > 0.4) if stretch == "turn" else (yaw_rate < 0.05) & (speed > 1.1)
    k = int(np.flatnonzero(wanted[3:])[0]) + 3 + (2 if stretch == "turn" else 0)
    assert speed[k] > 0.7 and (yaw_rate[k] > 0.4 if stretch == "turn" else yaw_rate[k] < 0.05)

    def cloud(j: int) -> np.ndarray:
        scan = simulation.scan(j)
        return _deskewed_in_map(scan.points, scan.time, poses, j)

    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate([cloud(j) for j in (k - 2, k - 1, k)])))
    target = target.voxel_down_sample(0.05)
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.4, max_nn=30))
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud(k + 1)))
    result = o3d.pipelines.registration.registration_icp(
        source, target, 0.2, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=50),
    )
    correction = result.transformation
    assert result.fitness > 0.7, result
    assert np.linalg.norm(correction[:3, 3]) < 0.02, correction
    assert np.degrees(Rotation.from_matrix(correction[:3, :3]).magnitude()) < 0.2


def test_deskewed_points_lie_on_the_world_mesh(small_runs: tuple[Path, Path, dict]) -> None:
    """GT file + world.json first pose + per-point time put every return onto the surface it hit."""
    import open3d as o3d

    a, _, _ = small_runs
    _, poses = read_tum(a / "ground_truth.tum")
    first = np.array(json.loads((a / "world.json").read_text())["first_scan_world_pose"])
    simulation = Simulation(SimulationConfig.from_options("orchard", seed=11, scans=40, **SMALL_ORCHARD))
    scene = simulation.world.raycasting_scene()
    k = 32
    scan = simulation.scan(k)
    in_world = _deskewed_in_map(scan.points, scan.time, poses, k) @ first[:3, :3].T + first[:3, 3]
    distance = scene.compute_distance(o3d.core.Tensor(in_world.astype(np.float32))).numpy()
    assert np.median(distance) < 0.01 and np.percentile(distance, 95) < 0.04
    # The same in a headland turn (GT straight from the session: it is what the file holds).
    turning = Simulation(SimulationConfig.from_options("orchard", seed=11, scans=300, **SMALL_ORCHARD))
    _, turn_poses = turning.ground_truth()
    steps = np.linalg.inv(turn_poses[:-1]) @ turn_poses[1:]
    j = int(np.argmax(Rotation.from_matrix(steps[:, :3, :3]).magnitude()))
    turn_scan = turning.scan(j)
    turn_world = _deskewed_in_map(turn_scan.points, turn_scan.time, turn_poses, j) @ first[:3, :3].T + first[:3, 3]
    turn_distance = scene.compute_distance(o3d.core.Tensor(turn_world.astype(np.float32))).numpy()
    assert np.median(turn_distance) < 0.01 and np.percentile(turn_distance, 95) < 0.04
    # Ignoring the motion (every point at the header pose) is visibly worse: the distortion is real.
    at_header = scan.points @ poses[k, :3, :3].T + poses[k, :3, 3]
    raw_world = at_header @ first[:3, :3].T + first[:3, 3]
    raw = scene.compute_distance(o3d.core.Tensor(raw_world.astype(np.float32))).numpy()
    assert np.percentile(raw, 95) > 2 * np.percentile(distance, 95)


def test_seasons_change_the_canopy_not_the_layout() -> None:
    worlds = {season: build_world("orchard", season=season, seed=3, layout=SMALL_ORCHARD)
              for season in ("spring", "summer", "autumn")}
    structure = {season: w.submesh(CANOPY_MATERIALS, exclude=True) for season, w in worlds.items()}
    assert np.array_equal(structure["spring"], structure["summer"])
    assert np.array_equal(structure["summer"], structure["autumn"])
    for material in (TRUNK, POST, WIRE, MATERIAL_IDS["sheet_metal"], MATERIAL_IDS["retroreflector"]):
        assert len(worlds["summer"].submesh([material])) > 0
    leaves = {season: len(w.submesh([LEAF])) for season, w in worlds.items()}
    assert leaves["spring"] < 0.5 * leaves["summer"] and leaves["spring"] < leaves["autumn"] < leaves["summer"]
    assert len(worlds["autumn"].submesh([FRUIT])) > 0 and len(worlds["summer"].submesh([FRUIT])) == 0
    # Another seed moves the trees.
    other = build_world("orchard", season="summer", seed=4, layout=SMALL_ORCHARD).submesh([TRUNK])
    assert not np.array_equal(other, worlds["summer"].submesh([TRUNK]))

    # Horizontal rays from the aisle through row 1's canopy at 1.8 m: more pass in spring.
    y = np.linspace(1.0, 19.0, 400)
    passed = {}
    for season, world in worlds.items():
        ground = world.terrain.height(np.full_like(y, 1.75), y)
        rays = np.column_stack([np.full_like(y, 1.75), y, ground + 1.8, np.full_like(y, 1.0), np.zeros_like(y), np.zeros_like(y)])
        import open3d as o3d

        hits = world.raycasting_scene().cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        t_hit = hits["t_hit"].numpy()
        passed[season] = float(np.mean(t_hit > 2.5))  # beyond row 1 (at x = 3.5)
    assert passed["spring"] > passed["autumn"] > passed["summer"] * 0.9
    assert passed["spring"] > 2 * passed["summer"] and 0.0 < passed["summer"] < 0.6


def test_route_is_smooth_and_respects_the_vehicle_limits() -> None:
    """Curvature eases in and out of turns (clothoids), so yaw rate never jumps."""
    simulation = Simulation(SimulationConfig.from_options("orchard", seed=5, cruises=2, opposite_cruise=True, **SMALL_ORCHARD))
    limits = simulation.vehicle_config
    t = np.arange(0.0, simulation.route.duration, 0.01)
    x, y, heading = simulation.route.planar_pose_at(t)
    speed = np.hypot(np.diff(x), np.diff(y)) / 0.01
    yaw_rate = np.diff(np.unwrap(heading)) / 0.01
    assert speed.max() <= limits.max_speed + 1e-3 and np.abs(yaw_rate).max() <= limits.max_turn_rate + 1e-2
    assert np.abs(np.diff(yaw_rate)).max() / 0.01 < 2.0  # bounded yaw acceleration (rad/s^2)
    assert np.abs(np.diff(speed)).max() / 0.01 <= limits.max_accel + 0.05
    poses = simulation.world_poses
    assert np.all(np.abs(poses[:, 2, 2]) > np.cos(np.radians(12)))  # roll/pitch from gentle terrain
    tilt = np.degrees(np.arccos(np.clip(poses[:, 2, 2], -1, 1)))
    assert tilt.max() > 0.3  # ... but the ground is not flat


def test_two_cruises_revisit_the_same_aisles() -> None:
    simulation = Simulation(SimulationConfig.from_options("orchard", seed=5, cruises=2, **SMALL_ORCHARD))
    parts = simulation.parts()
    assert [p["label"] for p in parts] == ["cruise 1", "cruise 2"]
    second_start = parts[1]["first_scan"]
    xy = simulation.world_poses[:, :2, 3]
    first, second = xy[:second_start], xy[second_start:]
    in_rows = (second[:, 1] > 0) & (second[:, 1] < SMALL_ORCHARD["row_length"])
    gaps = np.min(np.linalg.norm(second[in_rows, None, :] - first[None, :, :], axis=2), axis=1)
    assert np.all(gaps < 0.5) and np.median(gaps) > 0.15  # same aisles, small lateral offset
    aisles = np.unique(np.round(second[in_rows, 0] / 3.5 + 0.5))
    assert len(aisles) == 4  # 3 rows -> 4 aisles, all driven in both cruises


def test_opposite_cruise_and_reverse_route() -> None:
    forward = Simulation(SimulationConfig.from_options("orchard", seed=5, cruises=2, opposite_cruise=True, **SMALL_ORCHARD))
    t = np.linspace(0, forward.route.duration, 4000)
    x, y, heading = forward.route.planar_pose_at(t)
    second = t > forward.parts()[1]["first_scan"] * PERIOD
    aisle0 = np.abs(x + 1.75) < 0.6
    up = np.cos(heading - np.pi / 2) > 0.9
    assert np.any(aisle0 & ~second & up) and np.any(aisle0 & second & ~up) and not np.any(aisle0 & second & up & (y > 2) & (y < 18))

    backwards = Simulation(SimulationConfig.from_options("orchard", seed=5, cruises=2, reverse=True,
                                                         route_offset=(0.2, 0.0), **SMALL_ORCHARD))
    plain = Simulation(SimulationConfig.from_options("orchard", seed=5, cruises=2, **SMALL_ORCHARD))
    assert np.allclose(backwards.path.start[:2], np.array(plain.path.end[:2]) + [0.2, 0.0])
    assert backwards.path.length == pytest.approx(plain.path.length)
    with pytest.raises(LoopmapError, match="obstacle"):
        Simulation(SimulationConfig.from_options("orchard", seed=5, route_offset=(1.6, 0.0), **SMALL_ORCHARD))


def test_indoor_route_laps_with_one_reversed() -> None:
    simulation = Simulation(SimulationConfig.from_options("indoor", seed=2))
    assert [p["label"] for p in simulation.parts()] == ["lap 1", "lap 2 (reversed)"]
    t = np.linspace(0, simulation.route.duration, 20000)
    x, y, _ = simulation.route.planar_pose_at(t)
    winding = np.unwrap(np.arctan2(y, x))
    turn = np.argmax(winding)
    assert winding[turn] - winding[0] > 2 * np.pi * 0.95  # a full lap counter-clockwise ...
    assert winding[turn] - winding[-1] > 2 * np.pi * 0.95  # ... then a full lap clockwise
    scan = simulation.scan(100)
    materials = simulation.measure(100).material
    assert len(scan.points) > 20_000 and len(np.unique(materials)) >= 4
    assert simulation.preset.name == "vlp16" and scan.points[:, 2].max() < 2.3  # under the ceiling


def test_sensor_presets() -> None:
    simulation = Simulation(SimulationConfig.from_options("indoor", seed=2, sensor="os1-64", scans=5))
    scan = simulation.scan(3)
    assert scan.ring.max() == 63 and len(scan.points) > 40_000
    assert np.all(np.diff(scan.ring.astype(int)) >= 0)  # Ouster order: ring by ring
    top = scan.points[scan.ring == 0]
    assert np.all(np.arctan2(top[:, 2], np.linalg.norm(top[:, :2], axis=1)) > np.radians(21.0))
    hdl = Simulation(SimulationConfig.from_options("indoor", seed=2, sensor="hdl32", scans=5)).scan(1)
    assert hdl.ring.max() == 31 and 0.0 <= hdl.time.min() < PERIOD / 2170 and (2169 / 2170) * PERIOD <= hdl.time.max() < PERIOD


def test_bad_arguments_are_one_line_errors(tmp_path: Path) -> None:
    for kwargs, match in [
        ({"world": "forest"}, "unknown world"),
        ({"world": "orchard", "sensor": "hdl64"}, "unknown sensor"),
        ({"world": "orchard", "season": "winter"}, "unknown season"),
        ({"world": "orchard", "rowz": 3}, "unknown orchard simulation option 'rowz'"),
        ({"world": "orchard", "rows": 0}, "rows"),
        ({"world": "indoor", "scans": 0}, "scans"),
    ]:
        with pytest.raises(LoopmapError, match=match):
            run_simulate(out=tmp_path / "x", progress=False, **kwargs)
    assert not (tmp_path / "x").exists()

    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "keep.txt").write_text("mine")
    with pytest.raises(LoopmapError, match="not empty"):
        run_simulate("indoor", occupied, scans=2, progress=False)
    assert (occupied / "keep.txt").exists()
    summary = run_simulate("indoor", occupied, scans=2, force=True, progress=False, topic="/velodyne_points")
    assert summary["scans"] == 2 and not (occupied / "keep.txt").exists()
    assert (occupied / "bag" / "metadata.yaml").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["occupied"]


def test_simulation_options_describe_every_keyword() -> None:
    from pipelines.simulate import simulation_options

    orchard = simulation_options("orchard")
    assert {"rows", "row_length", "row_spacing", "max_speed", "mount_height", "opposite_cruise"} <= set(orchard)
    assert orchard["rows"]["default"] == 6 and orchard["rows"]["group"] == "layout"
    indoor = simulation_options("indoor")
    assert indoor["ring_length"]["default"] == 60.0 and indoor["mount_height"]["default"] < 1.0
    for name in indoor:  # every advertised option is accepted
        assert name in SimulationConfig.model_fields or SimulationConfig.from_options("indoor", **{name: indoor[name]["default"]})


def test_importing_the_pipeline_is_cheap() -> None:
    code = "import sys, pipelines.simulate; print(sorted(m for m in ('open3d', 'rosbags') if m in sys.modules))"
    output = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert output.strip() == "[]"


# -- randomized scenarios ---------------------------------------------------------------------


def test_random_scenarios_are_deterministic_per_seed() -> None:
    from slam.simulator.scenario import random_scenario

    assert random_scenario(5).to_yaml() == random_scenario(5).to_yaml()
    texts = {random_scenario(seed).to_yaml() for seed in range(20)}
    assert len(texts) == 20  # every seed its own scenario


def _drawn_values(scenario) -> list[tuple[str, object]]:
    """(range key, value) of every value a random scenario draws (see RANDOM_RANGES)."""
    platform = "handheld" if scenario.motion.swing > 0 else "robot"
    values: list[tuple[str, object]] = [("route.scans", scenario.scans), ("route.cruises", scenario.cruises),
                                        ("route.cruise_offset", scenario.cruise_offset),
                                        ("sensor.range_noise", scenario.sensor_setup.range_noise),
                                        ("sensor.dropout", scenario.sensor_setup.dropout)]
    for key in ("max_speed", "max_turn_rate", "max_accel", "max_lateral_accel", "mount_height", "mount_pitch", "mount_roll"):
        values.append((f"{platform}.{key}", scenario.vehicle[key]))
    motion = scenario.motion
    values += [("motion.stops", motion.stops), ("motion.stop_duration", motion.stop_duration),
               ("motion.reversal_length", motion.reversal_length), (f"{platform}.reversals", motion.reversals)]
    if platform == "handheld":
        values += [("handheld.swing", motion.swing), ("handheld.swing_hz", motion.swing_hz), ("handheld.bob", motion.bob)]
    else:
        values += [("robot.vibration", motion.vibration)]
    for key, value in scenario.layout.items():
        if key in ("turn_style", "landmarks"):
            continue
        group = scenario.world if scenario.world == "indoor" else (
            scenario.world if f"{scenario.world}.{key}" in RANDOM_RANGES else "block")
        values.append((f"{group}.{key}", value))
    return values


def test_every_drawn_value_lies_in_its_documented_range() -> None:
    """200 seeds, drawing only: each value within RANDOM_RANGES, and docs/simulator.md lists every range."""
    from slam.simulator.scenario import random_scenario

    seen: dict[str, set] = {"world": set(), "sensor": set(), "rate_hz": set(), "season": set(), "turn_style": set(),
                            "platform": set(), "per_point_time": set(), "landmarks": set()}
    for seed in range(200):
        scenario = random_scenario(seed)
        scenario.check()
        for key, value in _drawn_values(scenario):
            low, high = RANDOM_RANGES[key]
            assert low - 1e-9 <= value <= high + 1e-9, (seed, key, value)
        seen["world"].add(scenario.world)
        seen["sensor"].add(scenario.sensor)
        seen["rate_hz"].add(f"{scenario.sensor_setup.rate_hz:g}")
        seen["season"].add(scenario.season)
        seen["platform"].add("handheld" if scenario.motion.swing > 0 else "robot")
        seen["per_point_time"].add(scenario.sensor_setup.per_point_time)
        if scenario.world != "indoor":
            seen["turn_style"].add(scenario.layout["turn_style"])
            seen["landmarks"].add(scenario.layout["landmarks"])
    for key in ("world", "sensor", "rate_hz", "season", "turn_style", "platform"):
        assert seen[key] == set(RANDOM_CHOICES[key]), key  # every kind is drawn by some seed
    assert seen["per_point_time"] == {True, False} and seen["landmarks"] == {True, False}
    docs = (Path(__file__).parents[1] / "docs" / "simulator.md").read_text()
    missing = [key for key in [*RANDOM_RANGES, *RANDOM_CHOICES] if f"`{key}`" not in docs]
    assert not missing, f"docs/simulator.md does not list {missing}"


def test_every_corpus_seed_builds_its_world_and_route() -> None:
    """The randomized corpus's fixed seeds (benchmarks/bench_corpus.py, 1001-1040) and 20 more
    each make a world and a drivable route (seed 1023's small office ring once left no room for
    its courtyard planters and stopped the corpus)."""
    from slam.simulator.scenario import random_scenario

    for seed in [*range(1001, 1041), *range(20)]:
        assert Simulation(random_scenario(seed).resolved()).n_scans >= 150, seed


@pytest.mark.parametrize("seed", [1, 4, 22])  # a vineyard with a Livox at 20 Hz and no per-point
def test_random_scenarios_build_and_cast(seed: int) -> None:  # time; a hand-held orchard; an office with people
    from slam.simulator.scenario import random_scenario

    scenario = random_scenario(seed).resolved()
    simulation = Simulation(scenario)
    assert simulation.n_scans == scenario.scans >= 150
    scan = simulation.scan(min(60, simulation.n_scans - 1))
    assert len(scan.points) > 1000
    assert (scan.time is None) == (not scenario.sensor_setup.per_point_time)
    assert simulation.preset.rate_hz == scenario.sensor_setup.rate_hz


def test_randomized_run_replays_byte_identically(tmp_path: Path) -> None:
    """`--randomize` writes scenario.yaml; `--scenario` of that file gives the same bag and GT."""
    from slam.simulator.scenario import load_scenario, random_scenario

    first = run_map("simulate", "--randomize", "11", "--scans", "3", "--out", str(tmp_path / "a"), "--quiet")
    assert first.returncode == 0, first.stderr
    scenario = load_scenario(tmp_path / "a" / "scenario.yaml")
    assert scenario == random_scenario(11).with_options(scans=3).resolved()
    summary = run_simulate(scenario=tmp_path / "a" / "scenario.yaml", out=tmp_path / "b", progress=False)
    assert summary["scans"] == 3
    for name in ("bag/bag.mcap", "ground_truth.tum", "scenario.yaml"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    world = json.loads((tmp_path / "b" / "world.json").read_text())
    assert world["seed"] == 11 and world["sensor"]["name"] == scenario.sensor


def test_scenario_yaml_of_a_plain_run_replays_it(small_runs: tuple[Path, Path, dict], tmp_path: Path) -> None:
    a, _, _ = small_runs
    run_simulate(scenario=a / "scenario.yaml", out=tmp_path / "again", progress=False)
    assert (tmp_path / "again" / "bag" / "bag.mcap").read_bytes() == (a / "bag" / "bag.mcap").read_bytes()
    assert (tmp_path / "again" / "ground_truth.tum").read_text() == (a / "ground_truth.tum").read_text()


def test_bad_scenario_file_is_a_one_line_error(tmp_path: Path) -> None:
    from slam.errors import InputError
    from slam.simulator.scenario import load_scenario

    bad = tmp_path / "bad.yaml"
    for text, message in [
        ("world: orchard\nrows: 3\n", "rows"),  # a layout key outside `layout:`
        ("world: orchard\nlayout: {row_spacing: 1.0}\n", "row_spacing"),
        ("world: desert\n", "unknown world"),
        ("world: [orchard\n", "not valid YAML"),
        ("- 1\n- 2\n", "mapping"),
        ("world: indoor\nmotion: {swing: 90}\n", "swing"),
    ]:
        bad.write_text(text)
        with pytest.raises(InputError, match=message) as caught:
            load_scenario(bad)
        assert "\n" not in str(caught.value)
    with pytest.raises(InputError, match="cannot read"):
        load_scenario(tmp_path / "missing.yaml")
    result = run_map("simulate", "--scenario", str(bad), "--out", str(tmp_path / "x"))
    assert result.returncode == 2 and result.stderr.startswith("error: bad scenario"), result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    both = run_map("simulate", "orchard", "--randomize", "3", "--out", str(tmp_path / "x"))
    assert both.returncode == 2 and "give one of" in both.stderr
    assert not (tmp_path / "x").exists()


# -- what the scenarios add to the simulator -------------------------------------------------


def _scenario(world: str, **options) -> Simulation:
    from slam.simulator.scenario import Scenario

    return Simulation(Scenario.from_options(world, **options))


def test_three_point_turns_back_up_and_reach_the_next_aisle() -> None:
    simulation = _scenario("orchard", seed=5, rows=2, row_length=12.0, cruises=1, turn_style="three-point",
                           turn_radius=4.0, landmarks=False)
    route, cusps = simulation.route, simulation.path.cusps
    assert len(cusps) == 2  # one three-point turn between the two aisles: two gear changes
    assert np.allclose(np.interp(cusps, route.grid_s, route.grid_speed), 0.0)  # at rest at each cusp
    t = np.arange(0.0, route.duration, 0.01)
    x, y, heading = route.planar_pose_at(t)
    assert np.abs(np.diff(np.unwrap(heading))).max() < 0.02  # the vehicle never flips round
    velocity = np.column_stack([np.diff(x), np.diff(y)]) / 0.01
    along = velocity[:, 0] * np.cos(heading[:-1]) + velocity[:, 1] * np.sin(heading[:-1])
    assert along.min() < -0.3 and along.max() > 0.9  # it backs up, and drives forward
    in_rows = (y > 1.0) & (y < 11.0)
    assert np.any(in_rows & (np.abs(x + 1.75) < 0.3)) and np.any(in_rows & (np.abs(x - 1.75) < 0.3))
    # Far shallower than the headland a bulb turn of the same radius needs.
    from slam.simulator.world import OrchardLayout

    assert simulation.layout.resolved_headland < OrchardLayout(turn_style="bulb", turn_radius=4.0, landmarks=False).min_headland - 5


def test_stops_backups_and_sway_are_in_the_ground_truth() -> None:
    still = _scenario("orchard", seed=5, scans=400, rows=2, row_length=20.0, stops=2, stop_duration=3.0, reversals=1,
                      reversal_length=2.0)
    _, poses = still.ground_truth()
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    standing = np.flatnonzero(steps < 1e-6)
    runs = np.split(standing, np.flatnonzero(np.diff(standing) > 1) + 1)
    assert sum(len(r) >= 25 for r in runs) >= 2  # two 3 s stops (10 Hz scans)
    forward = np.einsum("ni,ni->n", np.diff(poses[:, :3, 3], axis=0), poses[:-1, :3, 0])
    assert forward.min() < -0.05 and 1.5 < -forward[forward < 0].sum() < 2.1  # one 2 m back-up
    plain = _scenario("orchard", seed=5, scans=400, rows=2, row_length=20.0)
    swaying = _scenario("orchard", seed=5, scans=400, rows=2, row_length=20.0, swing=6.0, bob=0.03)
    a, b = plain.world_poses, swaying.world_poses  # the same route, the sensor swaying on it
    sway = np.degrees(Rotation.from_matrix(np.transpose(a[:, :3, :3], (0, 2, 1)) @ b[:, :3, :3]).magnitude())
    assert 4.0 < sway.max() < 8.5 and np.median(sway) > 1.5
    lift = b[:, 2, 3] - a[:, 2, 3]
    assert 0.02 < np.abs(lift).max() <= 0.03 + 1e-9


def test_people_walk_through_the_scans_but_not_the_mesh() -> None:
    import open3d as o3d

    simulation = _scenario("indoor", seed=3, scans=200, ring_length=30.0, ring_width=14.0, people=8)
    walkers = simulation.walkers
    assert not np.allclose(walkers.positions(np.array([0.0])), walkers.positions(np.array([1.0])))
    scene = simulation.world.raycasting_scene()
    seen = 0
    for k in range(0, 200, 20):
        m = simulation.measure(k)
        person = m.material == MATERIAL_IDS["clothing"]
        if not person.any():
            continue
        seen += int(person.sum())
        poses = simulation.column_poses(k)[m.column]
        in_world = np.einsum("nij,nj->ni", poses[:, :3, :3], m.points) + poses[:, :3, 3]
        distance = scene.compute_distance(o3d.core.Tensor(in_world.astype(np.float32))).numpy()
        assert np.median(distance[person]) > 0.2 > np.median(distance[~person])  # off the mesh, in the corridor
    assert seen > 50
    assert "clothing" not in simulation.world.material_counts()


def test_livox_rosette_is_narrow_and_never_repeats() -> None:
    simulation = _scenario("indoor", seed=2, sensor="livox", scans=6)
    preset = simulation.preset
    first, second = preset.directions_at(0.0), preset.directions_at(0.1)
    assert first.shape == (4000, 6, 3) and not np.allclose(first, second)
    off_axis = np.degrees(np.arccos(np.clip(first[..., 0], -1, 1)))
    assert off_axis.max() < 70.4 / 2 + 3.0  # a forward cone, lasers included

    def cells(directions: np.ndarray) -> set:  # 0.25-degree cells of the field the beams pass through
        angles = np.degrees(np.arctan2(directions[..., 1:], directions[..., :1])).reshape(-1, 2)
        return set(map(tuple, np.round(angles / 0.25).astype(int)))

    one = cells(first)
    assert len(one | cells(second) | cells(preset.directions_at(0.2))) > 1.8 * len(one)  # frames fill the field
    scan = simulation.scan(3)
    assert scan.ring.max() == 5 and len(scan.points) > 10_000


def test_sensor_setup_reaches_the_bag(tmp_path: Path) -> None:
    from slam.io import open_source

    run_simulate("indoor", tmp_path / "fast", scans=3, rate_hz=20, per_point_time=False, mount_pitch=15.0,
                 range_noise=0.03, progress=False)
    source = open_source(tmp_path / "fast" / "bag")
    assert "time" not in source.info.fields and {"x", "ring", "intensity"} <= set(source.info.fields)
    scans = list(source)
    assert np.diff([s.stamp_ns for s in scans]).tolist() == [50_000_000, 50_000_000]
    world = json.loads((tmp_path / "fast" / "world.json").read_text())
    assert world["sensor"]["columns"] == 900 and world["sensor"]["range_noise"] == 0.03
    first = np.array(world["first_scan_world_pose"])
    assert first[2, 0] == pytest.approx(-np.sin(np.radians(15.0)), abs=1e-6)  # x looks 15 deg down (flat floor)


def test_vineyard_and_orchard_gaps_slopes_halls_and_glass() -> None:
    vines = build_world("vineyard", seed=3, layout={"rows": 2, "row_length": 12.0})
    apples = build_world("orchard", seed=3, layout={"rows": 2, "row_length": 12.0})
    top = {name: w.submesh([LEAF])[..., 2].max() - w.terrain.height(0.0, 6.0) for name, w in
           (("vines", vines), ("apples", apples))}
    assert top["vines"] < 2.6 < top["apples"]
    gappy = build_world("orchard", seed=3, layout={"rows": 2, "row_length": 12.0, "missing_trees": 0.4})
    assert 0.4 < len(gappy.submesh([TRUNK])) / len(apples.submesh([TRUNK])) < 0.8
    hill = build_world("orchard", seed=3, layout={"rows": 2, "row_length": 12.0, "slope": 10.0})
    rise = hill.terrain.height(-20.0, 6.0) - hill.terrain.height(20.0, 6.0)  # downhill toward +x
    assert rise == pytest.approx(40.0 * np.tan(np.radians(10.0)), abs=1.5)
    plain = build_world("indoor", seed=3)
    glazed = build_world("indoor", seed=3, layout={"glass_share": 1.0, "hall_length": 20.0})
    glass = MATERIAL_IDS["glass"]
    assert len(glazed.submesh([glass])) > len(plain.submesh([glass]))
    assert len(glazed.submesh([MATERIAL_IDS["painted_wall"]])) < len(plain.submesh([MATERIAL_IDS["painted_wall"]]))
