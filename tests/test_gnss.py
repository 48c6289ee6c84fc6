"""GNSS in `map build` (docs/gnss.md): a small simulated orchard with RTK fixes and multipath,
built with and without its fixes; the ENU/UTM frame; the floor factor's geometry."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import ahead, run_map, run_maps, simulate

LEVER_ARM = (0.0, 0.0, 0.5)


@ahead()
def gnss_session(folder: Path) -> dict[str, Path]:
    """A two-aisle orchard (one cruise) with 10 Hz RTK fixes and 10 % of the epochs in
    multipath bursts, built with its fixes ("on") and with ``gnss.enabled: false`` ("off")."""
    sim = simulate(folder / "sim", "orchard", seed=5, rows=2, row_length=8.0, cruises=1, max_speed=2.0, gnss=True,
                   gnss_multipath=0.1, gnss_lever_arm=list(LEVER_ARM))
    commands = []
    for name, enabled in (("on", True), ("off", False)):
        config = folder / f"{name}.yaml"
        config.write_text(f"preset: orchard\ngnss:\n  enabled: {str(enabled).lower()}\n  lever_arm: {list(LEVER_ARM)}\n")
        commands.append(["build", str(sim / "bag"), "--config", str(config), "--gt", str(sim / "ground_truth.tum"),
                         "--out", str(folder / name), "--quiet", "--no-report"])
    for result in run_maps(*commands):  # the two builds side by side
        assert result.returncode == 0, result.stderr
    return {"sim": sim, "on": folder / "on", "off": folder / "off"}


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_fix_topic_is_found_and_used(gnss_session) -> None:
    gnss = _summary(gnss_session["on"])["gnss"]
    world = json.loads((gnss_session["sim"] / "world.json").read_text())["gnss"]
    assert gnss["used"] and gnss["topic"] == "/gnss" and gnss["messages"] == world["messages"]
    assert gnss["dropped"]["no_fix"] == world["epochs"]["none"]
    assert gnss["priors"] > 0.5 * world["messages"]


def test_georeferenced_outputs(gnss_session) -> None:
    import yaml

    from slam.trajectory import read_tum

    out = gnss_session["on"]
    summary = _summary(out)
    assert summary["gnss"]["utm_epsg"] == 32632 and summary["georeference"]["crs"] == "EPSG:32632"
    origin = yaml.safe_load((out / "config.yaml").read_text())["gnss"]["origin"]
    assert origin == pytest.approx([summary["gnss"]["origin"][k] for k in ("latitude_deg", "longitude_deg", "height_m")])
    geojson = json.loads((out / "trajectory.geojson").read_text())
    line = geojson["features"][0]["geometry"]
    assert geojson["type"] == "FeatureCollection" and line["type"] == "LineString"
    stamps, _ = read_tum(out / "trajectory.tum")
    assert len(line["coordinates"]) == len(stamps)
    lon, lat = np.array(line["coordinates"])[:, :2].T
    assert np.all(np.abs(lat - 46.23) < 0.001) and np.all(np.abs(lon - 7.36) < 0.001)  # the simulator's origin
    assert len(geojson["features"]) == 1 + len(summary["gnss"]["outliers"])


def _georeferenced_error(sim: Path, out: Path) -> np.ndarray:
    """Per-scan distance (m) of the build's georeferenced position from the true one."""
    from slam.geodesy import EnuFrame
    from slam.trajectory import read_tum

    world = json.loads((sim / "world.json").read_text())
    gnss = _summary(out)["gnss"]
    truth_frame = EnuFrame(*(world["gnss"]["origin"][k] for k in ("latitude_deg", "longitude_deg", "height_m")))
    frame = EnuFrame(*(gnss["origin"][k] for k in ("latitude_deg", "longitude_deg", "height_m")))
    _, poses = read_tum(out / "trajectory.tum")
    geodetic = frame.to_geodetic((np.array(gnss["map_to_enu"])[None] @ poses)[:, :3, 3])
    estimated = truth_frame.to_enu(geodetic[:, 0], geodetic[:, 1], geodetic[:, 2])
    _, truth = read_tum(sim / "ground_truth.tum")  # same stamps: every scan has a pose
    truth = (np.array(world["first_scan_world_pose"])[None] @ truth)[:, :3, 3]
    return np.linalg.norm(estimated - truth, axis=1)


def test_multipath_is_listed_and_does_not_pull_the_map(gnss_session) -> None:
    sim, out = gnss_session["sim"], gnss_session["on"]
    multipath = set(json.loads((sim / "world.json").read_text())["gnss"]["multipath_stamps_ns"])
    summary = _summary(out)
    listed = {o["stamp_ns"] for o in summary["gnss"]["outliers"]}
    assert any(f"{len(listed)} GNSS fixes disagree" in line for line in summary["warnings"])  # the report's too
    assert len(multipath) >= 5
    assert len(listed & multipath) >= 0.8 * len(multipath)  # found
    assert len(listed - multipath) <= 0.2 * len(listed)  # and few good fixes taken for outliers
    # Multipath puts fixes 1-5 m off: the map stays within decimetres of the truth.
    error = _georeferenced_error(sim, out)
    assert np.sqrt(np.mean(error**2)) < 0.10 and error.max() < 0.25


def test_without_gnss_the_build_is_as_before(gnss_session) -> None:
    from slam.trajectory import read_tum

    out = gnss_session["off"]
    summary = _summary(out)
    assert "gnss" not in summary and "georeference" not in summary
    assert not (out / "trajectory.geojson").exists()
    _, poses = read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)  # the map frame: the first scan's
    # The on-build keeps that frame too (its ENU frame is a transform beside it).
    _, with_gnss = read_tum(gnss_session["on"] / "trajectory.tum")
    np.testing.assert_allclose(with_gnss[0], np.eye(4), atol=1e-6)


def test_las_export_carries_the_crs(gnss_session, tmp_path: Path) -> None:
    import laspy

    from pipelines.export import read_map

    out = gnss_session["on"]
    result = run_map("export", str(out), "--format", "las", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    las = laspy.read(tmp_path / "map.las")
    assert las.header.parse_crs().to_epsg() == 32632
    points, _ = read_map(out)
    assert len(las.points) == len(points)
    georeference = np.array(_summary(out)["georeference"]["map_to_crs"])
    expected = points[:50] @ georeference[:3, :3].T + georeference[:3, 3]
    np.testing.assert_allclose(np.column_stack([las.x, las.y, las.z])[:50], expected, atol=0.002)


def test_a_missing_gnss_topic_is_a_one_line_error(gnss_session, tmp_path: Path) -> None:
    result = run_map("build", str(gnss_session["sim"] / "bag"), "--gnss-topic", "/fix", "--out", str(tmp_path / "o"),
                     "--quiet")
    assert result.returncode != 0
    assert "no NavSatFix topic '/fix'" in result.stderr and "/gnss" in result.stderr
    assert "Traceback" not in result.stderr


def test_a_fix_without_covariance_is_taken_at_the_unknown_sigma() -> None:
    """A fix whose NavSatFix says ``position_covariance_type = 0`` (unknown) is weighed by
    ``gnss.unknown_sigma``, not by the covariance it carries (a driver's placeholder, here a
    centimetre): by default (5 m, over ``gnss.max_sigma``) it is dropped as a large covariance;
    with ``unknown_sigma: 0.5`` it is used with that std dev (twice it vertically). The
    simulator's fixes always report theirs (its no-fix epochs are dropped as no_fix first),
    so the builds above never reach this."""
    from slam.config import GnssConfig
    from slam.geodesy import EnuFrame
    from slam.gnss import gnss_priors
    from slam.io.gnss import COVARIANCE_TYPE_UNKNOWN, GnssFixes

    scans = 200  # 10 Hz around a circle of 5 m radius, the sensor's pose its position
    angles = np.linspace(0.0, 2 * np.pi, scans)
    scan_poses = np.tile(np.eye(4), (scans, 1, 1))
    scan_poses[:, 0, 3], scan_poses[:, 1, 3] = 5.0 * np.cos(angles), 5.0 * np.sin(angles)
    scan_stamps = np.arange(scans, dtype=np.int64) * 100_000_000
    at_fix = np.arange(0, scans, 5)  # 2 Hz fixes at scan stamps, exact positions
    frame = EnuFrame(46.23, 7.36, 480.0)
    kinds = np.where(np.arange(len(at_fix)) % 4 == 0, COVARIANCE_TYPE_UNKNOWN, 2)
    fixes = GnssFixes(topic="/fix", stamps_ns=scan_stamps[at_fix], geodetic=frame.to_geodetic(scan_poses[at_fix, :3, 3]),
                      status=np.full(len(at_fix), 2), covariance=np.tile(np.eye(3) * 1e-4, (len(at_fix), 1, 1)),
                      covariance_type=kinds)
    unknown = int(np.sum(kinds == COVARIANCE_TYPE_UNKNOWN))
    assert unknown >= 10

    def setup(config: GnssConfig):
        made, why = gnss_priors(fixes, config, scan_stamps, scan_poses, scan_stamps[::10], scan_poses[::10])
        assert made is not None, why
        return made

    default = setup(GnssConfig(origin=(46.23, 7.36, 480.0)))
    assert default.dropped["large_covariance"] == unknown
    assert len(default.priors) == len(at_fix) - unknown
    np.testing.assert_allclose(default.reported, np.tile(np.eye(3) * (1e-4 + 1e-6), (len(default.priors), 1, 1)))
    taken = setup(GnssConfig(origin=(46.23, 7.36, 480.0), unknown_sigma=0.5))
    assert taken.dropped["large_covariance"] == 0 and len(taken.priors) == len(at_fix)
    without = kinds[taken.used] == COVARIANCE_TYPE_UNKNOWN
    np.testing.assert_allclose(taken.reported[without], np.tile(np.diag([0.25, 0.25, 1.0]) + 1e-6 * np.eye(3),
                                                                (unknown, 1, 1)))
    np.testing.assert_allclose(taken.reported[~without], np.tile(np.eye(3) * (1e-4 + 1e-6), (len(at_fix) - unknown, 1, 1)))
    # The fixes are where the sensor was (no lever arm): the map -> ENU fit is the identity.
    np.testing.assert_allclose(taken.map_to_enu, np.eye(4), atol=1e-6)


def test_enu_frame_and_utm_zones() -> None:
    from slam.geodesy import EnuFrame

    frame = EnuFrame(-39.6, 176.8, 20.0)  # Hawke's Bay: southern hemisphere, zone 60
    assert frame.utm_epsg == 32760 and frame.utm_zone == "60S"
    assert EnuFrame(46.23, 7.36, 480.0).utm_epsg == 32632
    enu = np.array([[120.0, -80.0, 3.0], [0.0, 0.0, 0.0]])
    geodetic = frame.to_geodetic(enu)
    np.testing.assert_allclose(frame.to_enu(*geodetic.T), enu, atol=1e-6)
    assert geodetic[0, 0] < -39.6 and geodetic[0, 1] > 176.8  # south and east of the origin
    affine, residual = frame.enu_to_utm(np.array([[-200.0, -200.0, -5.0], [200.0, 200.0, 5.0]]))
    assert residual < 0.01
    scale = np.sqrt(abs(np.linalg.det(affine[:2, :2])))
    assert 0.9995 < scale < 1.001  # UTM's scale, not a rigid transform


def test_floor_factor_flattens_a_drifting_chain() -> None:
    """A straight run on a flat floor whose odometry climbs 1 % ends on the floor with the
    floor factors (the planes each keyframe sees are the true ones, and their std devs say so)."""
    from slam.config import GraphConfig, VerificationConfig
    from slam.graph import FloorPlane, optimize

    keyframes = 30
    odometry = np.tile(np.eye(4), (keyframes, 1, 1))
    pitch = np.radians(0.6)  # the drift: a small pitch per step makes the chain climb
    for i in range(1, keyframes):
        step = np.eye(4)
        step[:3, :3] = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
        step[0, 3] = 1.0
        odometry[i] = odometry[i - 1] @ step
    assert odometry[-1][2, 3] < -1.0  # the climb (pitching nose down: x forward, z up)
    floor = [FloorPlane(i, np.array([0.0, 0.0, 1.0]), 1.0, sigma_tilt=np.radians(0.05), sigma_height=0.005)
             for i in range(keyframes)]
    result = optimize(odometry, [], GraphConfig(floor="flat"), VerificationConfig(), floor=floor)
    assert np.max(np.abs(result.poses[:, 2, 3])) < 0.02
    assert result.poses[-1][0, 3] > 25.0  # it still went forward


def test_position_priors_and_floor_with_a_loop_under_gnc() -> None:
    """GNC copies every factor it weighs: position priors, floor factors and a loop together.
    The fixes (an ENU frame shifted and turned from the map frame) straighten a drifting
    chain, and the map -> ENU transform comes back with the map frame at the first keyframe."""
    from slam.config import GraphConfig, VerificationConfig
    from slam.geometry import yaw_rotation
    from slam.graph import FloorPlane, PositionPrior, PositionPriors, optimize
    from slam.types import LoopEdge

    truth = [np.eye(4)]
    odometry = [np.eye(4)]
    for i in range(1, 40):
        step = yaw_rotation(np.pi / 10 if i % 10 == 0 else 0.0)
        step[0, 3] = 1.0
        truth.append(truth[-1] @ step)
        odometry.append(odometry[-1] @ step @ yaw_rotation(0.01))
    truth, odometry = np.stack(truth), np.stack(odometry)
    map_to_enu = yaw_rotation(0.7)
    map_to_enu[:3, 3] = [100.0, -50.0, 3.0]
    lever = np.array([0.0, 0.0, 0.5])
    priors = [PositionPrior(i, lever, (map_to_enu @ truth[i] @ np.append(lever, 1.0))[:3], np.eye(3) * 0.02**2)
              for i in range(0, 40, 2)]
    loop = LoopEdge(query_id=39, match_id=0, query_stamp_ns=0, match_stamp_ns=0, distance=0.1, yaw=0.0,
                    accepted=True, fitness=0.9, rmse=0.05, transform=np.linalg.inv(truth[0]) @ truth[39],
                    information=np.eye(6))
    floor = [FloorPlane(i, np.array([0.0, 0.0, 1.0]), 1.0) for i in range(40)]
    start = yaw_rotation(0.65)  # a rough initial map -> ENU
    start[:3, 3] = [99.0, -49.0, 3.0]
    result = optimize(odometry, [loop], GraphConfig(floor="flat"), VerificationConfig(),
                      positions=PositionPriors(priors, start, "none"), floor=floor)
    assert np.max(np.linalg.norm(result.poses[:, :3, 3] - truth[:, :3, 3], axis=1)) < 0.05
    np.testing.assert_allclose(result.map_to_prior, map_to_enu, atol=0.02)
    np.testing.assert_allclose(result.poses[0], np.eye(4), atol=1e-9)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1", "mcap-ros1"])
def test_navsatfix_reads_back_from_every_storage(storage: str, tmp_path: Path) -> None:
    """Fixes written beside scans read back with status, covariance and stamps (mcap-ros1
    goes through the record walker)."""
    from slam.io import open_source
    from slam.io.gnss import read_gnss
    from slam.io.writer import write_bag
    from slam.simulator.gnss import encode_navsatfix
    from slam.types import Scan

    rng = np.random.default_rng(0)
    start = 1_700_000_000_000_000_000
    scans = [Scan(index=i, stamp_ns=start + i * 100_000_000, points=rng.normal(0, 5, (200, 3)).astype(np.float32),
                  intensity=np.ones(200, np.float32)) for i in range(3)]
    variances = np.array([4e-4, 4e-4, 1.6e-3])
    fixes = [(start + k * 50_000_000,
              lambda typestore, seq, k=k: encode_navsatfix(typestore, start + k * 50_000_000,
                                                           np.array([46.0, 7.0, 400.0 + k]), variances, k != 2, seq=seq))
             for k in range(5)]
    path = tmp_path / {"ros1": "b.bag", "mcap-ros1": "b.mcap"}.get(storage, "b")
    write_bag(path, scans, storage=storage, extra=[("/fix", "sensor_msgs/msg/NavSatFix", fixes)])
    read = read_gnss(open_source(path))
    assert read.topic == "/fix" and len(read) == 5
    assert read.status.tolist() == [2, 2, -1, 2, 2]
    np.testing.assert_array_equal(np.diff(read.stamps_ns), 50_000_000)
    np.testing.assert_allclose(read.geodetic[:, 2], 400.0 + np.arange(5))
    np.testing.assert_allclose(np.diagonal(read.covariance[0]), variances)
    assert read.covariance_type.tolist() == [2, 2, 0, 2, 2]
