"""A build says where its odometry is doubtful and which loops its graph still contradicts."""

from __future__ import annotations

import numpy as np
import pytest

from slam.geometry import yaw_rotation
from slam.health import CHI2_6DOF_99, BuildHealth, LoopResidual, assess_odometry, loop_residuals
from slam.types import LoopEdge


def _drive(n: int, speed: float = 1.5, rate: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    stamps = (np.arange(n) * 1e9 / rate).astype(np.int64)
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    t = np.arange(n) / rate
    poses[:, 0, 3] = speed * t
    poses[:, 1, 3] = 0.3 * np.sin(0.2 * t)  # a gentle weave
    return stamps, poses


def test_smooth_motion_is_healthy() -> None:
    stamps, poses = _drive(300)
    health = assess_odometry(range(300), stamps, poses)
    assert not health.velocity_jump.any()
    assert health.spans == []
    assert abs(health.speed[100] - 1.5) < 0.05


def test_a_registration_jump_is_named_by_its_scans() -> None:
    stamps, poses = _drive(300)
    poses[150:, 0, 3] += 0.8  # one scan registered 0.8 m ahead: 8 m/s in 0.1 s
    health = assess_odometry(range(1000, 1300), stamps, poses)
    assert health.velocity_jump[150] and health.velocity_jump[151]
    assert health.velocity_jump.sum() <= 3
    assert len(health.spans) == 1
    span = health.spans[0]
    assert span.first_scan == 1150 and span.last_scan in (1151, 1152)
    assert "velocity jump" in span.describe() and "1150" in span.describe()


def test_a_long_degenerate_stretch_is_a_span_and_a_lone_degenerate_scan_is_not() -> None:
    stamps, poses = _drive(300)
    degenerate = np.zeros(300, dtype=bool)
    degenerate[40] = True
    degenerate[200:260] = True
    health = assess_odometry(range(300), stamps, poses, degenerate)
    assert [(s.first_scan, s.last_scan) for s in health.spans] == [(200, 259)]
    assert health.spans[0].reasons == ["degenerate registration"]


def test_loop_residuals_tell_a_loop_the_graph_contradicts() -> None:
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[1, 0, 3], poses[2, 0, 3] = 1.0, 2.0
    agreeing = LoopEdge(query_id=2, match_id=0, query_stamp_ns=2, match_stamp_ns=0, distance=0.1, yaw=0.0,
                        accepted=True, transform=np.linalg.inv(poses[0]) @ poses[2])
    off = np.linalg.inv(poses[0]) @ poses[2]
    off[1, 3] += 0.5
    contradicted = LoopEdge(query_id=2, match_id=0, query_stamp_ns=2, match_stamp_ns=0, distance=0.1, yaw=0.0,
                            accepted=True, transform=off)
    rejected = LoopEdge(query_id=1, match_id=0, query_stamp_ns=1, match_stamp_ns=0, distance=0.9, yaw=None)
    information = np.eye(6) * 400.0  # 5 cm, 0.05 rad
    residuals = loop_residuals(poses, [agreeing, rejected, contradicted], [information, information], [1.0, 1.0])
    assert len(residuals) == 2
    assert residuals[0].consistent and residuals[0].chi2 < 1e-9
    assert not residuals[1].consistent and residuals[1].chi2 > CHI2_6DOF_99
    overruled = loop_residuals(poses, [agreeing], [information], [0.01])[0]
    assert not overruled.consistent


def test_pose_noise_at_20_hz_is_not_a_jump_but_a_jump_is() -> None:
    """Velocities are measured over at least 0.1 s: centimetre pose noise at 20 Hz (a jump in
    velocity of ~10 m/s^2 between consecutive scans) is not flagged, a 0.5 m slip is."""
    stamps, poses = _drive(600, rate=20.0)
    poses[:, :3, 3] += np.random.default_rng(4).normal(0.0, 0.01, (600, 3))
    health = assess_odometry(range(600), stamps, poses)
    assert health.spans == []
    poses[300:, 1, 3] += 0.5
    slipped = assess_odometry(range(600), stamps, poses)
    assert [(s.first_scan <= 300 <= s.last_scan) for s in slipped.spans] == [True]


def test_a_run_of_poorly_matched_scans_is_a_span() -> None:
    """The registration's inlier share far below the bag's own, for as long as the merging
    gap, is a stretch odometry guessed through; a lone poor scan is not."""
    stamps, poses = _drive(300)
    shares = np.random.default_rng(5).uniform(0.7, 0.8, 300)
    shares[50] = 0.1
    shares[120:140] = 0.15
    deviations = [None] + [0.01] * 299
    health = assess_odometry(range(300), stamps, poses, inlier_share=[None, *shares[1:]],
                             guess_deviation=deviations)
    assert health.poor_fit[50] and health.poor_fit[120:140].all()
    assert [(s.first_scan, s.last_scan) for s in health.spans] == [(120, 139)]
    assert health.spans[0].reasons == ["few points matched"]
    summary = health.summary()
    assert summary["poor_fit_scans"] == 21 and summary["guess_deviation_m"]["median"] == 0.01


def test_odometry_lost_for_the_whole_bag_is_flagged_throughout() -> None:
    """A bag whose every scan jumps (odometry lost from the start: 7 m/s zigzags for a walker)
    has no plausible motion of its own to compare with: it is held to what a platform can do."""
    stamps, poses = _drive(200, speed=1.0)
    poses[:, 1, 3] += np.where(np.arange(200) % 2 == 0, 0.35, -0.35)
    health = assess_odometry(range(200), stamps, poses)
    assert health.acceleration_limit == pytest.approx(9.81)
    assert health.velocity_jump[2:].mean() > 0.9
    assert [(s.first_scan, s.last_scan) for s in health.spans] == [(2, 199)]


def test_a_walkers_sway_is_motion_and_a_turn_registered_wrong_in_it_is_a_jump() -> None:
    """A hand-held sensor swayed 11 deg at 1.2 Hz turns with a median angular acceleration
    above 2 pi rad/s^2 (the simulator's walkers: 6.4-7.6 in truth) while its position moves
    smoothly: the odometry has not lost track, so the bag's own spread decides what a jump is,
    and a scan registered 30 deg off in yaw still is one."""
    stamps, poses = _drive(300, speed=1.0)
    t = np.arange(300) / 10.0
    poses[:, :3, :3] = [yaw_rotation(0.2 * np.sin(2 * np.pi * 1.2 * k))[:3, :3] for k in t]
    health = assess_odometry(range(300), stamps, poses)
    assert np.median(health.angular_acceleration[health.angular_acceleration > 0]) > 2 * np.pi
    assert not health.velocity_jump.any() and health.spans == []
    poses[150, :3, :3] = poses[150, :3, :3] @ yaw_rotation(np.radians(30.0))[:3, :3]
    turned = assess_odometry(range(300), stamps, poses)
    assert [(s.first_scan <= 150 <= s.last_scan) for s in turned.spans] == [True]
    assert turned.velocity_jump.sum() <= 4


def test_a_loop_between_places_made_on_unreliable_odometry_makes_the_map_doubtful() -> None:
    """The graph agreeing with a loop shows nothing where the odometry at both of its places
    is doubtful (a fresh corpus draw, 7674908: odometry lost from scan 1, 5 loops accepted, 4
    of them between places metres apart, and the map was reported as corrected); a loop from a
    doubtful stretch to a sound one is what loop closure is for, and leaves it corrected."""
    stamps, poses = _drive(300)
    degenerate = np.zeros(300, dtype=bool)
    degenerate[100:200] = True
    odometry = assess_odometry(range(300), stamps, poses, degenerate)
    assert [(s.first_scan, s.last_scan) for s in odometry.spans] == [(100, 199)]
    keyframe_scans = [0, 50, 120, 150, 180, 250]
    bridging = LoopResidual(query_id=3, match_id=1, chi2=0.5, weight=1.0)
    inside = LoopResidual(query_id=4, match_id=2, chi2=0.5, weight=1.0)

    sound = BuildHealth(odometry, [bridging], keyframe_scans)
    assert sound.map_status == "corrected" and sound.loops_on_unreliable_odometry == []
    doubtful = BuildHealth(odometry, [bridging, inside], keyframe_scans)
    assert doubtful.map_status == "doubtful"
    assert doubtful.loops_on_unreliable_odometry == [inside]
    assert any("1 of 2 accepted loops join places made where the odometry is unreliable (4-2)" in line
               for line in doubtful.warnings())
    assert doubtful.summary()["loops"]["on_unreliable_odometry"] == [{"query_id": 4, "match_id": 2}]
