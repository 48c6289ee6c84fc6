"""Ground constraints on simulated sessions (docs/gnss.md): the flat floor of an office
(``graph.floor: flat``, ``slam.floor``) and the patches of a sloping orchard
(``graph.floor: terrain``, ``slam.terrain``).

Keyframes and their segments are made from the simulator's scans placed by the exact
per-column ground truth (one keyframe per metre, as `map build` makes them), so the ground
fits are fits of real simulated clouds: walls, glass, grass, bumps. The odometry is the truth
with a drift added to every step, a climb and a pitch per metre (the z drift users of peer
mappers report); the tests
check that the factors take the drift out, and that they change nothing where the odometry did
not drift. The graph's own checks (an out-of-line factor dropped, too few agreeing keyframes,
GNC's loops with the floor) run on synthetic chains and keyframe planes, which put the outlier
exactly where the test needs it."""

from __future__ import annotations

import numpy as np
import pytest

from slam.config import GraphConfig, VerificationConfig


def _session(world: str, every: int, **options):
    """(keyframes, true keyframe poses, segments, world up in the map frame) of a simulated session."""
    from slam.geometry import voxel_downsample
    from slam.keyframes import Segment
    from slam.simulator import Simulation, SimulationConfig
    from slam.types import Keyframe

    simulation = Simulation(SimulationConfig.from_options(world, **options))
    to_map = np.linalg.inv(simulation.first_pose_world)
    stamps, truth = simulation.ground_truth()
    keyframes, poses, clouds = [], [], []
    travel, last = 0.0, None
    for index in range(0, simulation.n_scans, every):
        if last is not None:
            travel += float(np.linalg.norm(truth[index][:3, 3] - truth[last][:3, 3]))
        last = index
        if not keyframes or travel - keyframes[-1].travel >= 1.0:
            keyframes.append(Keyframe(len(keyframes), index, int(stamps[index]), truth[index], travel, None))
            poses.append(truth[index])
            clouds.append([])
        sweep = simulation.measure(index)
        columns = (to_map[None] @ simulation.column_poses(index))[sweep.column]
        in_map = np.einsum("nij,nj->ni", columns[:, :3, :3], sweep.points) + columns[:, :3, 3]
        frame = np.linalg.inv(poses[-1])
        clouds[-1].append(in_map @ frame[:3, :3].T + frame[:3, 3])
    segments = [Segment(k, voxel_downsample(np.concatenate(c).astype(np.float32), 0.1)[0], None)
                for k, c in enumerate(clouds)]
    up = to_map[:3, :3] @ np.array([0.0, 0.0, 1.0])  # the world's up in the map frame
    return keyframes, np.stack(poses), segments, up


def _drifted(truth: np.ndarray, up: np.ndarray, climb: float, pitch: float) -> np.ndarray:
    """The true keyframe chain as drifting odometry measures it: every step believed ``climb``
    metres per metre higher (along the world's up seen from the sensor) and turned ``pitch`` rad
    per metre about the sensor's y (what a biased registration of the ground does)."""
    from slam.geometry import rotation_matrix

    odometry = [truth[0]]
    for i in range(1, len(truth)):
        step = np.linalg.inv(truth[i - 1]) @ truth[i]
        length = float(np.linalg.norm(step[:3, 3]))
        error = np.eye(4)
        error[:3, :3] = rotation_matrix(np.array([0.0, pitch * length, 0.0]))
        error[:3, 3] = climb * length * (truth[i - 1][:3, :3].T @ up)
        odometry.append(odometry[-1] @ error @ step)
    return np.stack(odometry)


def _height_error(poses: np.ndarray, truth: np.ndarray, up: np.ndarray) -> np.ndarray:
    return np.abs((poses[:, :3, 3] - truth[:, :3, 3]) @ up)


@pytest.fixture(scope="module")
def office():
    # One lap of a small ring, VLP-16 pitched 12 deg down on a 1.6 m mast: the corridor walls
    # hold more points in any slicing plane than the sparse floor ahead does (issue 26).
    return _session("indoor", every=3, seed=5, ring_length=16.0, ring_width=10.0, scans=420,
                    sensor="vlp16", mount_pitch=12.0, mount_height=1.6, max_speed=1.5)


def test_floor_fits_are_the_floor_not_a_slice_through_the_walls(office) -> None:
    from slam.floor import floor_planes

    keyframes, truth, segments, up = office
    planes = floor_planes(keyframes, truth, segments, GraphConfig(floor="flat"))
    assert len(planes) >= 0.8 * len(keyframes)
    tilts, heights = [], []
    for plane in planes:
        seen = truth[plane.keyframe][:3, :3] @ plane.normal  # into the map frame
        tilts.append(np.degrees(np.arccos(np.clip(seen @ up, -1, 1))))
        heights.append(plane.height - (truth[plane.keyframe][:3, 3] @ up + 1.6))  # the map origin is 1.6 m up
    # The floor, not a slice through the walls (those were 12-19 deg off and a metre high);
    # a fit the agreement let through is within 3 sigma of what the fits show.
    assert np.median(tilts) < 0.3 and np.median(np.abs(heights)) < 0.01
    assert max(tilts) < 2.5 and np.max(np.abs(heights)) < 0.15


def test_floor_takes_out_the_height_drift_and_leaves_good_odometry_alone(office) -> None:
    from slam.floor import floor_planes
    from slam.graph import optimize

    keyframes, truth, segments, up = office
    config = GraphConfig(floor="flat")
    odometry = _drifted(truth, up, climb=0.005, pitch=np.radians(0.02))
    drift = _height_error(odometry, truth, up)
    assert drift[-1] > 0.15  # the drifted chain ends this far off the floor
    result = optimize(odometry, [], config, VerificationConfig(), floor=floor_planes(keyframes, odometry, segments, config))
    fixed = _height_error(result.poses, truth, up)
    assert fixed[-1] < 0.3 * drift[-1] and fixed.max() < 0.5 * drift.max()
    # The true chain: nothing to correct, and the factors weighed by the bag's own (no) drift
    # barely move it.
    exact = optimize(truth, [], config, VerificationConfig(), floor=floor_planes(keyframes, truth, segments, config))
    assert np.abs(exact.poses[:, :3, 3] - truth[:, :3, 3]).max() < 0.01
@pytest.fixture(scope="module")
def hillside():
    # Three cruises over two 16 m rows on a 10 deg hillside with bumps: the later cruises drive
    # over the first one's ground again.
    return _session("orchard", every=3, seed=3, rows=2, row_length=16.0, cruises=3, max_speed=2.0,
                    slope=10.0, slope_azimuth=30.0, bumps=2.0, sensor="vlp16")


def test_terrain_ties_the_second_cruise_to_the_ground_of_the_first(hillside) -> None:
    from slam.graph import optimize
    from slam.terrain import terrain_planes

    keyframes, truth, segments, up = hillside
    config = GraphConfig(floor="terrain")
    odometry = _drifted(truth, up, climb=0.005, pitch=np.radians(0.02))
    drift = _height_error(odometry, truth, up)
    assert drift.max() > 0.15
    planes = terrain_planes(keyframes, odometry, segments, config)
    assert len({plane.landmark for plane in planes}) >= 3  # patches driven over twice
    result = optimize(odometry, [], config, VerificationConfig(), floor=planes)
    fixed = _height_error(result.poses, truth, up)
    assert np.sqrt(np.mean(fixed**2)) < 0.3 * np.sqrt(np.mean(drift**2))
    # Without drift the factors, weighed by the bag's own (none), barely move the truth.
    exact = optimize(truth, [], config, VerificationConfig(), floor=terrain_planes(keyframes, truth, segments, config))
    assert np.abs(exact.poses[:, :3, 3] - truth[:, :3, 3]).max() < 0.03


def _straight_chain(keyframes: int, pitch_deg: float) -> np.ndarray:
    """Keyframes a metre apart along x on a level floor, as odometry that pitches nose down
    ``pitch_deg`` a step (so climbs: x forward, z up)."""
    from slam.geometry import rotation_matrix

    odometry = np.tile(np.eye(4), (keyframes, 1, 1))
    for i in range(1, keyframes):
        step = np.eye(4)
        step[:3, :3] = rotation_matrix(np.array([0.0, np.radians(pitch_deg), 0.0]))
        step[0, 3] = 1.0
        odometry[i] = odometry[i - 1] @ step
    return odometry


def _level_floor(keyframes: int, step: float = 0.0, at: int = 15):
    """Floor factors of ``keyframes`` keyframes on a level floor 1 m below, keyframe ``at``'s
    ``step`` metres off it (sigmas 0.2 deg, 1 cm)."""
    from slam.graph import FloorPlane

    return [FloorPlane(i, np.array([0.0, 0.0, 1.0]), 1.0 + (step if i == at else 0.0),
                       sigma_tilt=np.radians(0.2), sigma_height=0.01) for i in range(keyframes)]


def test_one_gross_floor_outlier_is_dropped_alone() -> None:
    """A keyframe that took a raised platform 0.5 m up for the floor: the first solve bends
    its neighbours towards it, and their factors look out of line too; dropped one at a time
    (the worst first, solved again), only the platform goes and the result is the graph's
    without it."""
    from slam.graph import optimize

    config = GraphConfig(floor="flat")
    odometry = _straight_chain(30, 0.3)
    assert odometry[-1][2, 3] < -1.0
    floor, platform = _level_floor(30), _level_floor(30, step=0.5)
    result = optimize(odometry, [], config, VerificationConfig(), floor=platform)
    assert result.floor_rejected == [15]  # dropping everything out of line after one solve lost 14 and 16
    without = optimize(odometry, [], config, VerificationConfig(), floor=floor[:15] + floor[16:])
    np.testing.assert_allclose(result.poses, without.poses, atol=1e-9)
    assert np.abs(result.poses[:, 2, 3]).max() < 0.02
    # Nothing out of line: nothing dropped.
    assert optimize(odometry, [], config, VerificationConfig(), floor=floor).floor_rejected == []


def test_a_small_step_the_graph_bends_to_fit_is_dropped_and_noise_is_not() -> None:
    """A keyframe whose floor is 10 cm up (ten of its 1 cm sigmas: a kerb, a mat): the loose
    odometry lets the graph bend that keyframe most of the way to it, and its residual in its
    own covariance is then a chi-square of 8.5, under the threshold; studentized (against the
    covariance its residual has when it agrees with the rest) it is 29, and it is dropped. A
    2 cm step, within what the fits scatter by, stays."""
    from slam.graph import optimize

    config = GraphConfig(floor="flat")
    odometry = _straight_chain(30, 0.3)
    result = optimize(odometry, [], config, VerificationConfig(), floor=_level_floor(30, step=0.10))
    assert result.floor_rejected == [15]
    assert np.abs(result.poses[:, 2, 3]).max() < 0.02
    assert optimize(odometry, [], config, VerificationConfig(), floor=_level_floor(30, step=0.02)).floor_rejected == []


def test_a_wall_slice_the_agreement_let_through_is_dropped_by_the_graph(office) -> None:
    """The office's own floor factors, one of them replaced by a slice through the walls
    (12 deg off, a metre high, as the old fit took them): the graph drops that one alone and
    ends where it ends without it."""
    from slam.floor import floor_planes
    from slam.geometry import rotation_matrix
    from slam.graph import optimize

    keyframes, truth, segments, up = office
    config = GraphConfig(floor="flat")
    odometry = _drifted(truth, up, climb=0.005, pitch=np.radians(0.02))
    planes = floor_planes(keyframes, odometry, segments, config)
    bad = len(planes) // 2
    planes[bad].normal = rotation_matrix(np.array([np.radians(12.0), 0.0, 0.0])) @ planes[bad].normal
    planes[bad].height -= 1.0
    result = optimize(odometry, [], config, VerificationConfig(), floor=planes)
    assert result.floor_rejected == [bad]
    without = optimize(odometry, [], config, VerificationConfig(), floor=planes[:bad] + planes[bad + 1:])
    np.testing.assert_allclose(result.poses, without.poses, atol=1e-9)


def _keyframes_seeing(floors: list[tuple[float, float] | None]):
    """(keyframes, odometry, segments) a metre apart along x on a level floor 1.5 m below the
    sensor, each keyframe's segment a 10 x 10 m patch of points under it with 5 mm noise:
    level where ``floors[i]`` is (0, 0), tilted (azimuth of the tilt axis, tilt in deg) where
    it is another pair (what a keyframe fitting a ramp or a wall slice sees), and only a
    ceiling (no floor) where it is None."""
    from slam.geometry import rotation_matrix
    from slam.keyframes import Segment
    from slam.types import Keyframe

    rng = np.random.default_rng(3)
    grid = np.stack(np.meshgrid(np.arange(-5.0, 5.0, 0.3), np.arange(-5.0, 5.0, 0.3)), axis=-1).reshape(-1, 2)
    keyframes, poses, segments = [], [], []
    for i, floor in enumerate(floors):
        pose = np.eye(4)
        pose[0, 3] = float(i)
        keyframes.append(Keyframe(i, 10 * i, 100_000_000 * i, pose, float(i), None))
        poses.append(pose)
        if floor is None:
            points = np.column_stack([grid, np.full(len(grid), 1.5)])
        else:
            azimuth, tilt = np.radians(floor[0]), np.radians(floor[1])
            turn = rotation_matrix(tilt * np.array([np.cos(azimuth), np.sin(azimuth), 0.0]))
            points = np.column_stack([grid, np.zeros(len(grid))]) @ turn.T + [0.0, 0.0, -1.5]
        points = points + rng.normal(0.0, 0.005, points.shape)
        segments.append(Segment(i, points.astype(np.float32), None))
    return keyframes, np.stack(poses), segments


def _floor_priors(floors: list[tuple[float, float] | None]):
    """``map build``'s floor step (indoor preset) on ``_keyframes_seeing(floors)``."""
    from pipelines.build_gnss import graph_priors
    from slam.config import load_config

    keyframes, poses, segments = _keyframes_seeing(floors)
    stamps = [keyframe.stamp_ns for keyframe in keyframes]
    return graph_priors(load_config("indoor"), None, stamps, poses, keyframes, poses, [None] * len(poses), segments)


def test_too_few_agreeing_keyframes_give_no_floor_factors_and_a_warning() -> None:
    from slam.floor import MIN_AGREEING

    level, unseen = (0.0, 0.0), None
    # Fewer than MIN_AGREEING keyframes, all on one floor.
    enough = _floor_priors([level] * MIN_AGREEING)
    assert len(enough.floor) == MIN_AGREEING and not enough.warnings
    too_few = _floor_priors([level] * (MIN_AGREEING - 1))
    assert too_few.floor == [] and any("no floor factors" in line for line in too_few.warnings)
    # Of 20 keyframes, 11 see the floor (the rest a ceiling only), then 9: under half.
    count = 20
    seen = _floor_priors([level] * 11 + [unseen] * (count - 11))
    assert sorted(plane.keyframe for plane in seen.floor) == list(range(11)) and not seen.warnings
    unseen_most = _floor_priors([level] * 9 + [unseen] * (count - 9))
    assert unseen_most.floor == [] and any("no floor factors" in line for line in unseen_most.warnings)
    # All 20 fit a plane, but 11, then 9, agree on one: the others are tilted 20 deg, each
    # about another axis (ramps or wall slices that agree with nothing).
    def tilted(n: int) -> list[tuple[float, float]]:
        return [(360.0 * k / n, 20.0) for k in range(n)]

    most = _floor_priors([level] * 11 + tilted(count - 11))
    assert sorted(plane.keyframe for plane in most.floor) == list(range(11)) and not most.warnings
    under_half = _floor_priors([level] * 9 + tilted(count - 9))
    assert under_half.floor == [] and any("no floor factors" in line for line in under_half.warnings)


def test_floor_with_gnc_loops_keeps_the_true_loops_and_the_floor_flat() -> None:
    """The default robust loops (GNC) with floor factors: GNC weighs the loops without the
    floor (it copies every factor, and OrientedPlane3Factor has no copy), then the floor is
    solved with the loops it kept. Two laps of a 10 m square whose odometry pitches and turns
    a little every metre; ten true loops from the second lap to the first and one false one
    (a keyframe said to be where one 14 m away is); one keyframe that took a platform 0.5 m
    up for the floor."""
    from slam.geometry import rotation_matrix, yaw_rotation
    from slam.graph import FloorPlane, optimize
    from slam.types import LoopEdge

    truth, odometry = [np.eye(4)], [np.eye(4)]
    for i in range(1, 80):
        step = yaw_rotation(np.pi / 2 if i % 10 == 0 else 0.0)
        step[0, 3] = 1.0
        drift = np.eye(4)
        drift[:3, :3] = rotation_matrix(np.array([0.0, np.radians(0.1), 0.002]))
        truth.append(truth[-1] @ step)
        odometry.append(odometry[-1] @ step @ drift)
    truth, odometry = np.stack(truth), np.stack(odometry)

    def loop(query: int, match: int, transform: np.ndarray) -> LoopEdge:
        return LoopEdge(query_id=query, match_id=match, query_stamp_ns=0, match_stamp_ns=0, distance=0.1, yaw=0.0,
                        accepted=True, fitness=0.9, rmse=0.05, transform=transform, information=np.eye(6))

    loops = [loop(40 + j, j, np.linalg.inv(truth[j]) @ truth[40 + j]) for j in range(0, 40, 4)]
    loops.append(loop(65, 5, np.eye(4)))  # false: 65 is across the square from 5
    floor = [FloorPlane(i, np.array([0.0, 0.0, 1.0]), 1.0 + (0.5 if i == 30 else 0.0), sigma_tilt=np.radians(0.2),
                        sigma_height=0.01) for i in range(80)]
    config = GraphConfig(floor="flat")
    assert config.robust_kernel == "gnc"
    result = optimize(odometry, loops, config, VerificationConfig(), floor=floor)
    assert result.loop_weights[:-1] == pytest.approx([1.0] * 10, abs=0.01) and result.loop_weights[-1] < 0.01
    assert result.floor_rejected == [30]
    assert np.abs(result.poses[:, 2, 3]).max() < 0.005  # flat (the z of the level floor's keyframes is 0)
    assert np.linalg.norm(result.poses[:, :2, 3] - truth[:, :2, 3], axis=1).max() < 0.15  # the false loop left out
    # The same loops without the floor: they hold the plan but not the height.
    loose = optimize(odometry, loops, config, VerificationConfig())
    assert np.abs(loose.poses[:, 2, 3]).max() > 0.1
