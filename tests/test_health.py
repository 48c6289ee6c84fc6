"""A build says where its odometry is doubtful and which loops its graph still contradicts."""

from __future__ import annotations

import numpy as np
import pytest

from slam.geometry import yaw_rotation
from slam.health import (
    CHI2_6DOF_99, BuildHealth, LoopResidual, assess_odometry, loop_residuals, reject_unsound_loops,
)
from slam.types import LoopEdge

VOXEL = 0.125  # m, the map voxel the odometry's noise is compared with (the orchard preset's)


def _drive(n: int, speed: float = 1.5, rate: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    stamps = (np.arange(n) * 1e9 / rate).astype(np.int64)
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    t = np.arange(n) / rate
    poses[:, 0, 3] = speed * t
    poses[:, 1, 3] = 0.3 * np.sin(0.2 * t)  # a gentle weave
    return stamps, poses


def test_smooth_motion_is_healthy() -> None:
    stamps, poses = _drive(300)
    health = assess_odometry(range(300), stamps, poses, resolution=VOXEL)
    assert not health.velocity_jump.any()
    assert health.spans == []
    assert abs(health.speed[100] - 1.5) < 0.05


def test_a_registration_jump_is_named_by_its_scans() -> None:
    stamps, poses = _drive(300)
    poses[150:, 0, 3] += 0.8  # one scan registered 0.8 m ahead: 8 m/s in 0.1 s
    health = assess_odometry(range(1000, 1300), stamps, poses, resolution=VOXEL)
    assert health.velocity_jump[150] and health.velocity_jump[151]
    assert health.velocity_jump.sum() <= 3
    assert len(health.spans) == 1
    span = health.spans[0]
    # The jump at 1150 is between the velocities over 1148-1149 and 1149-1150: 1149 is in it.
    assert span.first_scan == 1149 and span.last_scan in (1151, 1152)
    assert "velocity jump" in span.describe() and "1149" in span.describe()


def test_one_scan_registered_off_is_in_its_span() -> None:
    """A single scan turned 8 deg off its neighbours (corpus seed 1002, scan 307, a keyframe
    whose loop missed the truth by 11.7 deg) jumps in angular velocity most at the scans
    after it, and the span must still hold it."""
    stamps, poses = _drive(300)
    poses[150, :3, :3] = yaw_rotation(np.radians(8.0))[:3, :3]
    health = assess_odometry(range(300), stamps, poses, resolution=VOXEL)
    assert not health.velocity_jump[150] and health.velocity_jump[151]
    assert [(s.first_scan, s.last_scan) for s in health.spans] == [(150, 151)]


def test_a_long_degenerate_stretch_is_a_weak_span_and_a_lone_degenerate_scan_is_not() -> None:
    """Degeneracy is a risk, not an error seen: a run of it is reported as weakly constrained
    and the odometry there is not called unreliable."""
    stamps, poses = _drive(300)
    degenerate = np.zeros(300, dtype=bool)
    degenerate[40] = True
    degenerate[200:260] = True
    health = assess_odometry(range(300), stamps, poses, degenerate, resolution=VOXEL)
    assert health.spans == []
    assert [(s.first_scan, s.last_scan) for s in health.weak_spans] == [(200, 259)]
    assert health.weak_spans[0].reasons == ["degenerate registration"]
    assert "weakly constrained between scans 200 and 259" in health.weak_spans[0].describe()
    assert health.summary()["weakly_constrained"] == [
        {"first_scan": 200, "last_scan": 259, "reasons": ["degenerate registration"]}
    ]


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
    health = assess_odometry(range(600), stamps, poses, resolution=VOXEL)
    assert health.spans == []
    poses[300:, 1, 3] += 0.5
    slipped = assess_odometry(range(600), stamps, poses, resolution=VOXEL)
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
                             guess_deviation=deviations, resolution=VOXEL)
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
    health = assess_odometry(range(200), stamps, poses, resolution=VOXEL)
    assert health.position_noise > VOXEL
    assert health.acceleration_limit == pytest.approx(9.81)
    assert health.velocity_jump[2:].mean() > 0.9
    assert [(s.first_scan, s.last_scan) for s in health.spans] == [(1, 199)]
    assert health.spans[0].reasons[-1].startswith("scan-to-scan noise")


def test_jitter_below_the_map_voxel_is_not_lost_and_a_slide_in_it_is_found() -> None:
    """Odometry that jitters by 5 cm scan to scan (registration along a row: its median jump
    in velocity over 0.1 s is beyond 1 g) still makes a sound map at a 0.125 m voxel; the bag
    is judged against its own jitter, and a 2 m slide in it (a fresh corpus draw, 7674908,
    lost on a headland turn at scan 389) is named, not the whole bag. Held to a map voxel
    finer than the jitter, the same odometry is unreliable throughout."""
    stamps, poses = _drive(400, speed=1.0)
    poses[:, :3, 3] += np.random.default_rng(6).normal(0.0, 0.05, (400, 3))
    health = assess_odometry(range(400), stamps, poses, resolution=VOXEL)
    assert np.median(health.acceleration[health.acceleration > 0]) > 9.81
    assert 0.03 < health.position_noise < VOXEL
    assert health.spans == []
    poses[300:, 0, 3] += 2.0
    slid = assess_odometry(range(400), stamps, poses, resolution=VOXEL)
    assert len(slid.spans) == 1 and slid.spans[0].first_scan <= 300 <= slid.spans[0].last_scan < 320
    fine = assess_odometry(range(400), stamps, poses, resolution=0.02)
    assert [(s.first_scan, s.last_scan) for s in fine.spans] == [(1, 399)]


def test_a_walkers_sway_is_motion_and_a_turn_registered_wrong_in_it_is_a_jump() -> None:
    """A hand-held sensor swayed 11 deg at 1.2 Hz turns with a median angular acceleration
    above 2 pi rad/s^2 (the simulator's walkers: 6.4-7.6 in truth) while its position moves
    smoothly: the odometry has not lost track, so the bag's own spread decides what a jump is,
    and a scan registered 30 deg off in yaw still is one."""
    stamps, poses = _drive(300, speed=1.0)
    t = np.arange(300) / 10.0
    poses[:, :3, :3] = [yaw_rotation(0.2 * np.sin(2 * np.pi * 1.2 * k))[:3, :3] for k in t]
    health = assess_odometry(range(300), stamps, poses, resolution=VOXEL)
    assert np.median(health.angular_acceleration[health.angular_acceleration > 0]) > 2 * np.pi
    assert not health.velocity_jump.any() and health.spans == []
    poses[150, :3, :3] = poses[150, :3, :3] @ yaw_rotation(np.radians(30.0))[:3, :3]
    turned = assess_odometry(range(300), stamps, poses, resolution=VOXEL)
    assert [(s.first_scan <= 150 <= s.last_scan) for s in turned.spans] == [True]
    assert turned.velocity_jump.sum() <= 4


def _loop(query_id: int, match_id: int) -> LoopEdge:
    return LoopEdge(query_id=query_id, match_id=match_id, query_stamp_ns=query_id, match_stamp_ns=match_id,
                    distance=0.1, yaw=0.0, accepted=True, reason="accepted")


def test_a_loop_with_a_place_made_on_unreliable_odometry_is_rejected() -> None:
    """A place laid out in part by odometry in error is smeared and ICP onto it measures that
    error (corpus seed 1005: four loops 0.3-0.8 m and 3-7 deg off the truth, within 0.05 m
    and 0.1 deg of the odometry; fresh seed 5171539: a keyframe just past a 21 deg slip,
    whose place holds the slip, closed a loop 21 deg off): no check can tell it, so such a
    loop is left out, whichever end. Loops between places of sound odometry, and loops in a
    weakly constrained (degenerate) stretch, are kept: no error was seen there."""
    stamps, poses = _drive(300)
    shares = np.full(300, 0.8)
    shares[100:200] = 0.1
    degenerate = np.zeros(300, dtype=bool)
    degenerate[220:280] = True
    odometry = assess_odometry(range(300), stamps, poses, degenerate, inlier_share=list(shares), resolution=VOXEL)
    assert [(s.first_scan, s.last_scan) for s in odometry.spans] == [(100, 199)]
    assert [(s.first_scan, s.last_scan) for s in odometry.weak_spans] == [(220, 279)]
    # Per keyframe, the scans its place is made of (slam.keyframes.place_scan_windows).
    windows = [(0, 0), (20, 50), (90, 120), (130, 150), (160, 180), (205, 230), (240, 260), (270, 290), (190, 215)]
    sound, bridging, inside, weak, past_the_slip = _loop(7, 1), _loop(3, 1), _loop(4, 2), _loop(6, 5), _loop(8, 0)
    spans = odometry.place_spans(windows)
    assert [bool(held) for held in spans] == [False, False, True, True, True, False, False, False, True]
    rejected = reject_unsound_loops([sound, bridging, inside, weak, past_the_slip], spans)
    assert rejected == [bridging, inside, past_the_slip]
    assert not inside.accepted and inside.reason == "place made on unreliable odometry (scans 100-199)"
    assert sound.accepted and weak.accepted and sound.reason == "accepted"

    residuals = [LoopResidual(7, 1, chi2=0.5, weight=1.0), LoopResidual(6, 5, chi2=0.5, weight=1.0)]
    health = BuildHealth(odometry, residuals, [(3, 1), (4, 2)])
    assert health.map_status == "corrected"
    assert any("2 verified loops left out because a place of theirs was made where the odometry is "
               "unreliable (3-1, 4-2)" in line for line in health.warnings())
    assert health.summary()["loops"]["rejected_on_unreliable_odometry"] == [
        {"query_id": 3, "match_id": 1}, {"query_id": 4, "match_id": 2}
    ]
    assert BuildHealth(odometry, [LoopResidual(7, 1, chi2=100.0, weight=1.0)]).map_status == "doubtful"
