"""Odometry backends in a featureless corridor, where point-to-point ICP stalls, and the
odometry stream every command runs (``make_odometry``).

The corridor is a simulated office floor with 120 m long corridors, pillars and doors only every
15 m and no cabinets: for long stretches the walls, floor and ceiling are all a scan sees.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

from conftest import ahead, run_map, simulate

from slam.config import LoopmapConfig, load_config
from slam.evaluation import absolute_trajectory_error
from slam.graph import odometry_covariance
from slam.io import open_source
from slam.odometry import make_backend, make_odometry
from slam.odometry.degeneracy import OdometryUncertainty, covariance_shape, scan_constraint
from slam.trajectory import read_tum


@dataclass
class Run:
    stamps: np.ndarray
    poses: np.ndarray
    information: list


def _travel(poses: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())


@ahead()
def corridor(folder: Path) -> Path:
    return simulate(folder / "sim", "indoor", scans=250, ring_length=120.0, ring_width=12.0, bay=15.0,
                    cabinets_per_10m=0.0)


def _odometry(corridor: Path, backend: str) -> Run:
    config = load_config("indoor", {"odometry": {"backend": backend}})
    odometry = make_backend(config.odometry)
    stamps, poses, information = [], [], []
    for scan in open_source(corridor / "bag"):
        step = odometry.register(scan)
        stamps.append(scan.stamp_ns)
        poses.append(step.pose)
        information.append(step.information)
    return Run(np.array(stamps), np.stack(poses), information)


@pytest.fixture(scope="module")
def gicp_run(corridor: Path) -> Run:
    return _odometry(corridor, "gicp")


@pytest.mark.slow
def test_kiss_icp_stalls_where_gicp_tracks(corridor: Path, gicp_run: Run) -> None:
    ground_truth = read_tum(corridor / "ground_truth.tum")
    true_travel = _travel(ground_truth[1][: len(gicp_run.poses)])
    assert true_travel > 20.0  # the test needs a long straight stretch

    kiss = _odometry(corridor, "kiss-icp")
    kiss_error = absolute_trajectory_error((kiss.stamps, kiss.poses), ground_truth)
    # Point-to-point ICP barely moves along the corridor: the stall this backend exists for.
    assert _travel(kiss.poses) < 0.8 * true_travel
    assert kiss_error.rmse > 1.0

    gicp_error = absolute_trajectory_error((gicp_run.stamps, gicp_run.poses), ground_truth)
    assert abs(_travel(gicp_run.poses) - true_travel) < 0.03 * true_travel
    assert gicp_error.rmse < 0.25


def test_corridor_scans_are_flagged_degenerate_along_the_corridor(corridor: Path, gicp_run: Run) -> None:
    stamps, truth = read_tum(corridor / "ground_truth.tum")
    constraints = [
        scan_constraint(h, pose, degenerate_ratio=0.05)
        for h, pose in zip(gicp_run.information, gicp_run.poses) if h is not None
    ]
    assert np.mean([c.degenerate for c in constraints]) > 0.5
    # The weakest direction is the direction of travel (the corridor axis), in the map frame.
    heading = truth[40, :3, 3] - truth[10, :3, 3]
    heading /= np.linalg.norm(heading)
    along = [abs(float(c.weak_direction @ heading)) for c in constraints[10:40]]
    assert np.median(along) > 0.9


def test_odometry_covariances_are_larger_along_the_corridor(gicp_run: Run) -> None:
    config = load_config("indoor")
    uncertainty = OdometryUncertainty(config.graph.max_odometry_inflation)
    covariances = []
    last_keyframe = gicp_run.poses[0]
    for k, (pose, h) in enumerate(zip(gicp_run.poses, gicp_run.information)):
        uncertainty.add(pose, h)
        if k % 10 == 9:  # a keyframe every ~1 m, as the tracker makes them here
            shape = uncertainty.take(pose)
            relative = np.linalg.inv(last_keyframe) @ pose
            covariances.append(odometry_covariance(float(np.linalg.norm(relative[:3, 3])), 0.0, config.graph, shape))
            last_keyframe = pose
    for covariance in covariances:
        assert np.allclose(covariance, covariance.T)
        assert np.linalg.eigvalsh(covariance).min() > 0
    # Keyframe frame: x is forward (along the corridor), y across it.
    along = np.array([c[3, 3] for c in covariances])
    across = np.array([c[4, 4] for c in covariances])
    assert np.median(along / across) > 4.0
    isotropic = load_config("indoor", {"graph": {"odometry_information": "isotropic"}}).graph
    plain = odometry_covariance(1.0, 0.0, isotropic, covariances[0])
    assert plain[3, 3] == pytest.approx(plain[4, 4])


def test_covariance_shape_of_an_isotropic_hessian_is_the_identity() -> None:
    assert np.allclose(covariance_shape(np.eye(6) * 5e4, max_inflation=400.0), np.eye(6))
    weak_x = np.diag([1.0, 1.0, 1.0, 1.0, 100.0, 100.0]) * 1e3
    shape = covariance_shape(weak_x, max_inflation=400.0)
    assert shape[3, 3] == pytest.approx(100.0) and shape[4, 4] == pytest.approx(1.0)
    capped = covariance_shape(np.diag([1.0, 1.0, 1.0, 1e-9, 1.0, 1.0]), max_inflation=400.0)
    assert capped[3, 3] == pytest.approx(400.0)



def _interval_run(scans: list, every: int, preset: str = "indoor", backend: str = "gicp") -> list:
    config = load_config(preset, {"odometry": {"register_every": every, "backend": backend}, "input": {"min_points": 100}})
    odometry = make_odometry(config)
    steps = []
    for scan in scans:
        steps += odometry.add(scan)
    return steps + odometry.finish()


def test_every_scan_registered_is_plain_registration(corridor: Path, gicp_run: Run) -> None:
    steps = _interval_run(list(open_source(corridor / "bag")), every=1)
    assert [scan.stamp_ns for scan, _ in steps] == list(gicp_run.stamps)
    assert np.allclose(np.stack([step.pose for _, step in steps]), gicp_run.poses, atol=1e-6)


def test_scans_left_unregistered_get_poses_between_their_neighbours(corridor: Path, gicp_run: Run) -> None:
    scans = list(open_source(corridor / "bag"))
    steps = _interval_run(scans, every=2)
    assert [scan.index for scan, _ in steps] == [scan.index for scan in scans]
    registered = np.array([step.information is not None for _, step in steps])
    registered[0] = True  # the first scan starts the map: registered, with nothing to register to
    # The robot drives smoothly: nearly every second scan is left out, never two in a row.
    assert 0.45 < 1.0 - registered.mean() <= 0.5
    assert not np.any(~registered[1:] & ~registered[:-1])
    assert registered[-1]  # the last scan waited for nothing: it was registered at the end
    poses = np.stack([step.pose for _, step in steps])
    for k in np.flatnonzero(~registered):
        before, here, after = poses[k - 1, :3, 3], poses[k, :3, 3], poses[k + 1, :3, 3]
        span = np.linalg.norm(after - before)
        assert np.linalg.norm(here - before) <= span + 1e-9 and np.linalg.norm(here - after) <= span + 1e-9
    ground_truth = read_tum(corridor / "ground_truth.tum")
    every_scan = absolute_trajectory_error((gicp_run.stamps, gicp_run.poses), ground_truth).rmse
    interval = absolute_trajectory_error((np.array([scan.stamp_ns for scan, _ in steps]), poses), ground_truth).rmse
    assert interval < 1.5 * every_scan + 0.02


def test_scans_without_points_keep_their_place_among_waiting_scans(corridor: Path) -> None:
    scans = [scan for _, scan in zip(range(40), open_source(corridor / "bag"))]
    empty = {20, 21, 39}  # 39: the end comes while a scan waits and an empty one follows it
    scans = [replace(scan, points=scan.points[:10], intensity=None, ring=None, time=None) if scan.index in empty
             else scan for scan in scans]
    steps = _interval_run(scans, every=2)
    assert [scan.index for scan, _ in steps] == [scan.index for scan in scans]
    assert {scan.index for scan, step in steps if step is None} == empty
    assert steps[38][1].information is not None  # the newest scan with points, registered at the end


@pytest.fixture(scope="module")
def rows(rows_sim: Path) -> Path:
    """A short simulated orchard (3 rows of 20 m, conftest.py), where both backends track."""
    return rows_sim


@pytest.mark.slow
def test_kiss_icp_leaves_scans_out_too(rows: Path) -> None:
    """The stream asks any backend whether the motion is smooth: KISS-ICP answers by its own
    adaptive threshold; interpolating the scans it leaves out costs little accuracy, and with
    ``register_every: 1`` the stream is plain registration."""
    scans = list(open_source(rows / "bag", scan_range=(0, 120)))
    truth = read_tum(rows / "ground_truth.tum")
    kiss = make_backend(load_config("orchard", {"odometry": {"backend": "kiss-icp"}}).odometry)
    plain = np.stack([kiss.register(scan).pose for scan in scans])
    every_scan = _interval_run(scans, every=1, preset="orchard", backend="kiss-icp")
    # KISS-ICP's multi-threaded reductions differ in the last bits from run to run
    assert np.allclose(np.stack([step.pose for _, step in every_scan]), plain, atol=1e-6)

    config = load_config("orchard", {"odometry": {"backend": "kiss-icp", "register_every": 2}})
    odometry = make_odometry(config)
    interval, waited, rough = [], 0, 0
    for scan in scans:
        smooth = odometry.odometry.smooth
        ready = odometry.add(scan)
        waited += not ready  # left out: its step comes with the next registered scan's
        # After a registration that corrected its guess beyond the threshold, the next scan
        # registers at once: the full rate while the motion is not smooth.
        assert smooth or ready
        rough += not smooth
        interval += ready
    assert rough >= 1
    interval += odometry.finish()
    assert [scan.index for scan, _ in interval] == [scan.index for scan in scans]
    assert 0.2 * len(scans) < waited <= len(scans) / 2
    stamps = np.array([scan.stamp_ns for scan in scans])
    errors = [
        absolute_trajectory_error((stamps, poses), truth).rmse
        for poses in (plain, np.stack([step.pose for _, step in interval]))
    ]
    assert errors[1] < 1.5 * errors[0] + 0.02


def test_register_every_changes_the_steps_and_one_registers_each_scan(corridor: Path) -> None:
    """``make_odometry`` honours ``odometry.register_every`` for every command that runs it."""
    scans = [scan for _, scan in zip(range(60), open_source(corridor / "bag"))]
    config = load_config("indoor")
    assert config.odometry.register_every == 1
    odometry = make_odometry(config)
    every = [step for scan in scans for _, step in odometry.add(scan)]
    assert all(step.information is not None for step in every[1:])
    halved = _interval_run(scans, every=2)
    assert sum(step.information is None for _, step in halved) > 20


def test_a_config_without_a_preset_runs_the_default_preset() -> None:
    assert LoopmapConfig().model_dump() == load_config("default").model_dump()
    assert LoopmapConfig().odometry.backend == "gicp"
    for preset in ("default", "orchard", "indoor"):
        assert load_config(preset).odometry.register_every == 1


def test_max_threads_zero_is_all_cores_resolved_once_in_the_config() -> None:
    cores = os.cpu_count()
    assert load_config("default").odometry.max_threads == cores
    assert load_config("default", {"odometry": {"max_threads": 0}}).odometry.max_threads == cores
    gicp = make_odometry(load_config("default")).odometry
    assert gicp.threads == cores  # the per-point steps; each registration's sums run on one thread
    # KISS-ICP has one thread setting, its registration's reduction: one thread, so that the
    # same input gives the same poses under any load (tests/test_determinism.py).
    kiss = make_odometry(load_config("default", {"odometry": {"backend": "kiss-icp"}})).odometry
    assert kiss.kiss.config.registration.max_num_threads == 1
    assert load_config("default", {"odometry": {"max_threads": 1}}).odometry.max_threads == 1


@ahead()
def swaying_sensor(folder: Path) -> Path:
    """A hand-held OS1-64 on an office floor, swaying 7 degrees at 0.9 Hz (60 scans)."""
    out = folder / "sway"
    result = run_map("simulate", "indoor", "--out", str(out), "--scans", "60", "--sensor", "os1-64",
                     "--swing", "7.0", "--swing-hz", "0.9", "--quiet")
    assert result.returncode == 0, result.stderr
    return out


def test_deskewing_from_continuity_follows_a_swaying_sensor(swaying_sensor: Path) -> None:
    """A hand-held sway changes the motion within a few sweeps: the recent average velocity
    deskews it late, and each registered pose lands nearer the sweep's middle than its stamp.
    Deskewed again with the motion that makes each sweep start where the last one ended, and
    kept where the sweep then lies closer to the map, the scan-to-scan rotations follow the
    truth more closely, on every preset (the orchard's nearest voxel means, the others' voxel
    Gaussians)."""
    from scipy.spatial.transform import Rotation

    scans = list(open_source(swaying_sensor / "bag"))
    stamps, truth = read_tum(swaying_sensor / "ground_truth.tum")

    def rotation_error(preset: str, continuity: bool) -> float:
        config = load_config(preset, {"odometry": {"gicp": {"deskew_from_continuity": continuity}}})
        odometry = make_backend(config.odometry)
        poses = np.stack([odometry.register(scan).pose for scan in scans])
        true = truth[np.searchsorted(stamps, [scan.stamp_ns for scan in scans])]
        errors = [
            Rotation.from_matrix((np.linalg.inv(np.linalg.inv(true[k - 1]) @ true[k])
                                  @ (np.linalg.inv(poses[k - 1]) @ poses[k]))[:3, :3]).magnitude()
            for k in range(1, len(poses))
        ]
        return float(np.sqrt(np.mean(np.square(errors))))

    for preset, bound in (("default", 0.5), ("orchard", 0.6), ("indoor", 0.7)):  # 0.36, 0.47, 0.55 measured
        assert load_config(preset, {}).odometry.gicp.deskew_from_continuity, preset
        assert rotation_error(preset, True) < bound * rotation_error(preset, False), preset


def test_the_local_map_holds_each_sweep_as_it_was_registered(swaying_sensor: Path) -> None:
    """Where the sweep deskewed again from continuity is kept, its pose is that sweep's
    registration, so the local map must receive that sweep, not the first deskewing: the
    first one placed at the second one's pose blurs the map the next scans register to (on
    lost-by-all Livox orchard 1032 it made 7.5 m of 0.24, docs/odometry.md). A voxel map fed
    every step's own sweep at its pose, in order, is the odometry's map exactly."""
    import small_gicp

    config = load_config("orchard", {}).odometry
    assert config.gicp.deskew_from_continuity
    odometry = make_backend(config)
    replayed = small_gicp.GaussianVoxelMap(config.gicp.map_voxel_size)
    replayed.set_lru(horizon=config.gicp.map_horizon, clear_cycle=10)
    deskewed_again = 0
    for scan in open_source(swaying_sensor / "bag"):
        prepared = odometry.prepare(scan)
        step = odometry.register_sweep(scan.stamp_ns, prepared)
        deskewed_again += step.sweep is not prepared
        points = np.ascontiguousarray(step.sweep.deskewed_centroids(config.voxel_size), dtype=np.float64)
        replayed.insert(small_gicp.PointCloud(points), step.pose)
    assert deskewed_again > 0  # else the test would not see which sweep the map got
    np.testing.assert_array_equal(np.asarray(replayed.voxel_points()), np.asarray(odometry.local_map.voxel_points()))


@ahead()
def vibrating_vineyard(folder: Path) -> Path:
    """A randomized vineyard (corpus draw 1020350: OS1-64 at 10 Hz, 0.3 m/s between rows of
    canopy, grass and bumps; 159 scans), where the fit along the rows is held by a few trunks
    and posts."""
    result = run_map("simulate", "--randomize", "1020350", "--out", str(folder / "sim"), "--quiet")
    assert result.returncode == 0, result.stderr
    return folder / "sim"


def test_nearest_mean_correspondences_do_not_jitter_along_the_rows(vibrating_vineyard: Path) -> None:
    """Matched to the voxel a point falls in, the orchard fit jumps scan to scan along the row
    (a voxel's Gaussian changes where the point crosses its face); matched to the nearest
    voxel mean it does not: the motion between scans is closer to the truth and so is the
    trajectory (docs/odometry.md)."""
    scans = list(open_source(vibrating_vineyard / "bag"))
    truth = read_tum(vibrating_vineyard / "ground_truth.tum")
    stamps = np.array([scan.stamp_ns for scan in scans])
    true_poses = truth[1][np.searchsorted(truth[0], stamps)]
    jitter, ate = {}, {}
    for correspondences in ("voxel", "nearest"):
        config = load_config("orchard", {"odometry": {"gicp": {"correspondences": correspondences}}})
        odometry = make_backend(config.odometry)
        poses = np.stack([odometry.register(scan).pose for scan in scans])
        errors = [
            (np.linalg.inv(np.linalg.inv(true_poses[k - 1]) @ true_poses[k]) @ np.linalg.inv(poses[k - 1]) @ poses[k])[:3, 3]
            for k in range(1, len(poses))
        ]
        jitter[correspondences] = float(np.sqrt(np.mean(np.square(errors))))
        ate[correspondences] = absolute_trajectory_error((stamps, poses), truth).rmse
    assert jitter["nearest"] < 0.6 * jitter["voxel"], jitter
    assert ate["nearest"] < ate["voxel"], ate
