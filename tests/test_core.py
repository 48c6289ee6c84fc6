"""The pieces under `map build`: config, pose graph, trajectory correction, staged outputs,
odometry on real scans, place verification, ATE."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slam.config import LoopmapConfig, load_config
from slam.errors import LoopmapError
from slam.evaluation import absolute_trajectory_error
from slam.geometry import (
    deskew, interpolate_poses, transform_points, voxel_centroids, voxel_downsample, yaw_rotation,
)
from slam.types import LoopEdge


def _pose(x: float, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    pose = yaw_rotation(yaw)
    pose[:2, 3] = [x, y]
    return pose


# -- config ------------------------------------------------------------------------------

def test_presets_resolve_and_derive_defaults() -> None:
    for name in ("default", "orchard", "indoor"):
        config = load_config(name)
        assert config.odometry.voxel_size > 0
        assert config.loops.verification.inlier_distance == config.loops.verification.voxel_size
        assert config.loops.exclude_recent == config.keyframes.place_length


def test_user_file_starts_from_a_preset_and_errors_name_the_key(tmp_path: Path) -> None:
    good = tmp_path / "mine.yaml"
    good.write_text("preset: orchard\nkeyframes:\n  place_length: 12\n")
    config = load_config(good)
    assert config.keyframes.place_length == 12 and config.odometry.backend == "gicp"
    typo = tmp_path / "typo.yaml"
    typo.write_text("keyframes:\n  plce_length: 12\n")
    with pytest.raises(LoopmapError, match="keyframes.plce_length"):
        load_config(typo)


def test_config_yaml_round_trips(tmp_path: Path) -> None:
    config = load_config("indoor")
    path = tmp_path / "resolved.yaml"
    path.write_text(config.to_yaml())
    assert load_config(path) == config


def test_config_files_that_cannot_be_read_are_one_line_errors(tmp_path: Path) -> None:
    """A preset chain that loops and a file that is not UTF-8 text name the file, not a traceback."""
    (tmp_path / "a.yaml").write_text(f"preset: {tmp_path / 'b.yaml'}\n")
    (tmp_path / "b.yaml").write_text(f"preset: {tmp_path / 'a.yaml'}\n")
    with pytest.raises(LoopmapError, match="comes back to"):
        load_config(tmp_path / "a.yaml")
    (tmp_path / "binary.yaml").write_bytes(b"\xff\xfe\x00keyframes: 1\n")
    with pytest.raises(LoopmapError, match="binary.yaml"):
        load_config(tmp_path / "binary.yaml")


# -- geometry ----------------------------------------------------------------------------

def test_deskew_moves_points_to_the_stamp_frame() -> None:
    rng = np.random.default_rng(0)
    world = rng.uniform(-10, 10, (500, 3))
    delta = _pose(1.0, 0.2, 0.1)  # motion over one 0.1 s sweep
    times = rng.uniform(0, 0.1, 500)
    # Each point observed from the pose at its own time (first order, as deskew assumes).
    from slam.geometry import scaled_motion

    poses = np.stack([scaled_motion(delta, t / 0.1) for t in times])
    observed = np.einsum("nji,nj->ni", poses[:, :3, :3], world - poses[:, :3, 3])
    assert np.allclose(deskew(observed, times, delta, 0.1), world, atol=1e-9)


def test_rotation_vectors_and_matrices_match_scipy_up_to_a_half_turn() -> None:
    from scipy.spatial.transform import Rotation

    from slam.geometry import rotation_matrix, rotation_vector

    rotations = Rotation.random(500, random_state=2)
    tiny = Rotation.from_rotvec(np.random.default_rng(3).normal(size=(20, 3)) * 1e-9)
    half_turn = Rotation.from_rotvec([[np.pi - 1e-6, 0.0, 0.0], [0.0, 0.0, 0.0]])
    for batch in (rotations, tiny, half_turn):
        vectors = np.array([rotation_vector(m) for m in batch.as_matrix()])
        assert np.allclose(vectors, batch.as_rotvec(), atol=1e-9)
        assert np.allclose(np.stack([rotation_matrix(v) for v in vectors]), batch.as_matrix(), atol=1e-12)


def test_a_sweeps_sample_is_one_deskewed_point_per_raw_voxel() -> None:
    from slam.odometry import Sweep

    rng = np.random.default_rng(1)
    raw = rng.uniform(-20, 20, (4000, 3))
    intensity = rng.uniform(0, 100, 4000)
    times = np.sort(rng.uniform(0, 0.1, 4000))
    sweep = Sweep(raw, intensity, times, _pose(0.8, 0.1, 0.3), 0.1)
    points, kept_intensity = sweep.deskewed_sample(1.0)
    expected, expected_intensity = voxel_downsample(sweep.deskew_all(), 1.0, intensity)
    occupied = len(np.unique(np.floor(raw / 1.0), axis=0))
    assert len(points) == occupied < len(raw)
    # Each kept point is the deskewed copy of a raw point, with that point's intensity.
    full = sweep.deskew_all()
    rows = [int(np.flatnonzero(intensity == value)[0]) for value in kept_intensity]
    assert np.allclose(points, full[rows], atol=1e-12)
    # Deskewed already: the same as thinning the deskewed points.
    points, kept_intensity = sweep.deskewed_sample(1.0)
    assert np.array_equal(points, expected) and np.array_equal(kept_intensity, expected_intensity)


def test_voxel_downsample_keeps_one_point_per_cell_with_its_attribute() -> None:
    points = np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [1.5, 0, 0]])
    kept, intensity = voxel_downsample(points, 1.0, np.array([1.0, 2.0, 3.0]))
    assert len(kept) == 2 and intensity[0] in (1.0, 2.0) and intensity[1] == 3.0
    rng = np.random.default_rng(1)
    cloud = rng.uniform(-20, 20, (50_000, 3))
    thinned, _ = voxel_downsample(cloud, 0.5, None)
    cells = np.floor(thinned / 0.5)
    assert len(np.unique(cells, axis=0)) == len(thinned) == len(np.unique(np.floor(cloud / 0.5), axis=0))


def test_voxel_downsample_keeps_the_first_point_of_each_voxel_and_is_idempotent() -> None:
    rng = np.random.default_rng(2)
    base = rng.uniform(-30, 30, (5000, 3))
    cloud = np.concatenate([base + rng.normal(0, 0.05, base.shape) for _ in range(4)])
    intensity = rng.random(len(cloud))
    kept, kept_intensity = voxel_downsample(cloud, 0.25, intensity)
    first = np.sort(np.unique(np.floor(cloud / 0.25), axis=0, return_index=True)[1])
    assert np.array_equal(kept, cloud[first]) and np.array_equal(kept_intensity, intensity[first])
    # The grid is absolute, so thinning again at the same voxel (map.db after Place.thinned) keeps all.
    assert np.array_equal(voxel_downsample(kept, 0.25)[0], kept)
    # Coordinates and point count beyond what one packed int64 holds take the other path.
    far = np.array([[0.0, 0.0, 0.0], [1e6, 1e6, 1e6], [1e6 + 0.4, 1e6, 1e6], [0.3, 0.0, 0.0]])
    assert np.array_equal(voxel_downsample(far, 1e-4)[0], far)
    assert np.array_equal(voxel_downsample(far, 1.0)[0], far[[0, 1]])


def test_voxel_centroids_average_points_and_attributes() -> None:
    points = np.array([[0.1, 0.0, 0.0], [0.3, 0.2, 0.0], [1.2, 0.0, 0.0]])
    means, times = voxel_centroids(points, 1.0, np.array([0.01, 0.03, 0.05]))
    order = np.argsort(means[:, 0])
    assert np.allclose(means[order], [[0.2, 0.1, 0.0], [1.2, 0.0, 0.0]])
    assert np.allclose(times[order], [0.02, 0.05])


def test_interpolate_poses_is_exact_at_the_ends_and_halfway() -> None:
    poses = np.stack([_pose(0.0), _pose(2.0, yaw=np.pi / 2)])
    out = interpolate_poses(np.array([0.0, 1.0]), poses, np.array([0.0, 0.5, 1.0, 2.0]))
    assert np.allclose(out[0], poses[0]) and np.allclose(out[2], poses[1]) and np.allclose(out[3], poses[1])
    assert np.allclose(out[1], _pose(1.0, yaw=np.pi / 4))


# -- pose graph --------------------------------------------------------------------------

def _drifting_square(n: int = 40, drift_per_step: float = 0.01):
    """Truth: a closed square loop; odometry: every step rotated by a small extra yaw."""
    truth, odometry = [np.eye(4)], [np.eye(4)]
    step = 4 * 10.0 / n
    for i in range(1, n + 1):
        turn = np.pi / 2 if i % (n // 4) == 0 else 0.0
        relative = _pose(step, yaw=turn)
        truth.append(truth[-1] @ relative)
        odometry.append(odometry[-1] @ relative @ yaw_rotation(drift_per_step))
    return np.stack(truth), np.stack(odometry)


def test_a_true_loop_pulls_the_drifted_end_back_and_a_false_one_is_resisted() -> None:
    from slam.graph import optimize

    truth, odometry = _drifting_square()
    config = LoopmapConfig()
    last = len(truth) - 1
    true_loop = LoopEdge(
        query_id=last, match_id=0, query_stamp_ns=0, match_stamp_ns=0, distance=0.1, yaw=0.0,
        accepted=True, fitness=0.9, rmse=0.05,
        transform=np.linalg.inv(truth[0]) @ truth[last], information=np.eye(6),
    )
    before = np.linalg.norm(odometry[last, :3, 3] - truth[last, :3, 3])
    result = optimize(odometry, [true_loop], config.graph, config.loops.verification)
    after = np.linalg.norm(result.poses[last, :3, 3] - truth[last, :3, 3])
    assert before > 1.0 and after < 0.2 * before
    assert np.allclose(result.poses[0], np.eye(4), atol=1e-6)

    # A wrong loop (claims keyframe 20 sits on keyframe 0) next to the true one: the robust
    # kernel keeps the true geometry instead of folding the square.
    false_loop = LoopEdge(
        query_id=20, match_id=0, query_stamp_ns=0, match_stamp_ns=0, distance=0.1, yaw=0.0,
        accepted=True, fitness=0.9, rmse=0.05, transform=np.eye(4), information=np.eye(6),
    )
    result = optimize(odometry, [true_loop, false_loop], config.graph, config.loops.verification)
    assert np.linalg.norm(result.poses[20, :3, 3] - result.poses[0, :3, 3]) > 10.0


def test_without_loops_the_odometry_comes_back_unchanged() -> None:
    from slam.graph import optimize

    _, odometry = _drifting_square()
    config = LoopmapConfig()
    result = optimize(odometry, [], config.graph, config.loops.verification)
    assert np.allclose(result.poses, odometry)


def test_scan_poses_follow_their_keyframes_corrections() -> None:
    from slam.mapping import correct_scan_poses

    scan_stamps = np.arange(5) * 100
    scans = np.stack([_pose(float(i)) for i in range(5)])
    keyframe_stamps = np.array([0, 400])
    keyframes_odometry = scans[[0, 4]]
    keyframes_optimized = np.stack([scans[0], _pose(4.0, 2.0)])  # end moved 2 m sideways
    corrected = correct_scan_poses(scan_stamps, scans, keyframe_stamps, keyframes_odometry, keyframes_optimized)
    assert np.allclose(corrected[:, 1, 3], [0.0, 0.5, 1.0, 1.5, 2.0])


# -- outputs -----------------------------------------------------------------------------

def test_staged_output_leaves_nothing_when_the_job_fails(tmp_path: Path) -> None:
    from pipelines.output import staged_output_dir

    out = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with staged_output_dir(out) as staging:
            (staging / "map.ply").write_text("half")
            raise RuntimeError("crash mid-write")
    assert list(tmp_path.iterdir()) == []
    with staged_output_dir(out) as staging:
        (staging / "map.ply").write_text("whole")
    assert (out / "map.ply").read_text() == "whole"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


# -- odometry and verification on real scans ---------------------------------------------

@pytest.fixture(scope="module")
def short_orchard(rows_sim: Path) -> Path:
    """150 scans along 3 rows of 20 m (conftest.py)."""
    return rows_sim


@pytest.mark.parametrize("backend", ["kiss-icp", "gicp"])
def test_odometry_with_deskew_tracks_a_simulated_orchard(short_orchard: Path, backend: str) -> None:
    """Deskewed VLP-16 sweeps along tree rows; the deskew feedback must not oscillate."""
    from slam.io import open_source
    from slam.odometry import make_backend
    from slam.trajectory import read_tum

    odometry = make_backend(load_config("orchard", {"odometry": {"backend": backend}}).odometry)
    stamps, poses = [], []
    for scan in open_source(short_orchard / "bag"):
        assert scan.time is not None
        poses.append(odometry.register(scan).pose)
        stamps.append(scan.stamp_ns)
    truth = read_tum(short_orchard / "ground_truth.tum")
    error = absolute_trajectory_error((np.array(stamps), np.stack(poses)), truth)
    travelled = np.linalg.norm(np.diff(truth[1][:, :3, 3], axis=0), axis=1).sum()
    assert travelled > 10.0
    assert error.rmse < 0.02 * travelled


def test_place_alignment_recovers_the_real_registration_pair(real_data: Path) -> None:
    import open3d as o3d

    from slam.registration import align_places

    pair = real_data / "registration_pair"
    target = np.asarray(o3d.io.read_point_cloud(str(pair / "target.ply")).points)
    source = np.asarray(o3d.io.read_point_cloud(str(pair / "source.ply")).points)
    truth = np.loadtxt(pair / "T_target_source.txt")
    ver = load_config("default").loops.verification
    start = truth.copy()
    start[:3, 3] += [0.8, -0.5, 0.0]  # a revisit a metre off
    result = align_places(source, target, start, ver)
    assert np.linalg.norm(result.transform[:3, 3] - truth[:3, 3]) < 0.15
    assert result.fitness > 0.5
    assert np.allclose(result.information, result.information.T)
    # The scores come from ICP's last stage: as Open3D evaluates the final transform itself.
    from slam.registration import prepare_cloud

    reg = o3d.pipelines.registration
    src, tgt = prepare_cloud(source, ver), prepare_cloud(target, ver)
    distance = float(ver.inlier_distance)
    evaluation = reg.evaluate_registration(src, tgt, distance, result.transform)
    assert result.fitness == evaluation.fitness
    assert result.correspondences == len(evaluation.correspondence_set)
    assert result.rmse == pytest.approx(evaluation.inlier_rmse, rel=1e-12)
    # The information is the point-to-plane Hessian per pair: its translation block is the
    # mean outer product of unit normals, of trace 1.
    assert np.trace(result.information[3:, 3:]) == pytest.approx(1.0, rel=1e-5)  # normals are float32-unit


def test_ate_of_a_known_perturbation() -> None:
    stamps = np.arange(50) * 100_000_000
    truth = np.stack([_pose(0.5 * i) for i in range(50)])
    offset = np.stack([_pose(0.5 * i, y=0.3) for i in range(50)])
    moved = np.stack([_pose(5.0, 3.0, 0.7) @ p for p in truth])
    assert absolute_trajectory_error((stamps, offset), (stamps, truth), align="none").rmse == pytest.approx(0.3)
    assert absolute_trajectory_error((stamps, moved), (stamps, truth)).rmse == pytest.approx(0.0, abs=1e-9)
    assert transform_points(np.eye(4), np.zeros((1, 3))).shape == (1, 3)


def test_recent_place_points_are_the_union_of_the_recent_segments_one_per_voxel() -> None:
    from slam.keyframes import RecentPlacePoints

    rng = np.random.default_rng(4)
    recent = RecentPlacePoints(voxel_size=0.5, length=4.0)
    segments = []
    for travel in np.arange(0.0, 10.0, 1.0):  # overlapping segments: voxels seen again and again
        points = rng.uniform(-6, 6, (800, 3)) + [travel, 0.0, 0.0]
        segments.append((travel, points))
        recent.add(points, rng.uniform(0, 1, 800).astype(np.float32), travel)
        points_now, intensity_now = recent.within(travel)
        cells = lambda p: {tuple(c) for c in np.floor(p / 0.5).astype(int)}  # noqa: E731
        expected = set().union(*(cells(p) for t, p in segments if t >= travel - 4.0))
        assert cells(points_now) == expected and len(points_now) == len(expected) == len(intensity_now)
    recent.add(rng.uniform(-6, 6, (10, 3)), None, 10.0)  # a part without intensity: none for all
    assert recent.within(10.0)[1] is None


def test_place_scan_windows_name_the_scans_each_place_is_made_of() -> None:
    """Each scan sees one point of its own (0.25 m apart in the map frame), so a place's points
    say which scans made it: from the window's first scan to the keyframe's own."""
    from slam.config import KeyframeConfig
    from slam.keyframes import KeyframeTracker, place_scan_windows

    config = KeyframeConfig(distance=1.0, place_length=3.0, place_voxel_size=0.1, place_max_range=1000.0)
    tracker = KeyframeTracker(config, map_voxel_size=0.05)
    stepped = np.cumsum(0.25 * (1.0 + 0.6 * np.sin(np.arange(80))))  # uneven steps, always forward
    for scan, x in enumerate(stepped):
        pose = np.eye(4)
        pose[0, 3] = x
        tracker.add_scan(scan, scan * 100_000_000, pose, np.array([[0.0, 10.0, 0.0]]), None)
    tracker.finish()
    windows = place_scan_windows(tracker.keyframes, config.place_length)
    assert len(tracker.keyframes) > 10
    for keyframe, (first, last) in zip(tracker.keyframes, windows):
        seen = transform_points(keyframe.pose, keyframe.place.points)[:, 0]
        scans = {int(np.argmin(np.abs(stepped - x))) for x in seen}
        assert (min(scans), max(scans)) == (first, last) == (min(scans), keyframe.scan_index)


def test_assemble_map_in_chunks_keeps_one_point_per_voxel_of_the_whole() -> None:
    from slam.keyframes import Segment
    from slam.mapping import assemble_map

    rng = np.random.default_rng(3)
    segments, poses = [], []
    for k in range(6):  # overlapping segments, so voxels repeat across chunks
        points = rng.uniform(-5, 5, (3000, 3)).astype(np.float32)
        segments.append(Segment(k, points, rng.uniform(0, 1, 3000).astype(np.float32)))
        poses.append(_pose(0.5 * k, 0.0, 0.1 * k))
    poses = np.stack(poses)
    whole, whole_intensity = assemble_map(segments, poses, 0.5, chunk_points=10**9)
    chunked, chunked_intensity = assemble_map(segments, poses, 0.5, chunk_points=4000)
    cells = lambda p: {tuple(c) for c in np.floor(p / 0.5).astype(int)}  # noqa: E731
    assert len(chunked) == len(whole) == len(cells(chunked)) and cells(chunked) == cells(whole)
    assert len(chunked_intensity) == len(chunked)


@pytest.mark.parametrize("method", ["point-to-plane", "gicp"])
def test_alignment_estimates_only_the_surfaces_its_method_uses(real_data: Path, method: str) -> None:
    """A loop query is only ever a source: the alignment leaves it without normals (most of a
    place's preparation), and is the same as from a source that has them. The target's
    normals give the alignment's information whatever the method."""
    import open3d as o3d

    from slam.registration import align_clouds, ensure_normals, prepare_cloud

    pair = real_data / "registration_pair"
    target = np.asarray(o3d.io.read_point_cloud(str(pair / "target.ply")).points)
    source = np.asarray(o3d.io.read_point_cloud(str(pair / "source.ply")).points)
    truth = np.loadtxt(pair / "T_target_source.txt")
    ver = load_config("default", {"loops": {"verification": {"method": method}}}).loops.verification
    src, tgt = prepare_cloud(source, ver), prepare_cloud(target, ver)
    lean = align_clouds(src, tgt, truth, ver)
    assert src.has_normals() is False
    assert tgt.has_normals()
    assert src.has_covariances() is tgt.has_covariances() is (method == "gicp")
    full = align_clouds(
        ensure_normals(prepare_cloud(source, ver), ver), ensure_normals(prepare_cloud(target, ver), ver), truth, ver
    )
    # Open3D's threaded sums differ in the last bits from one run to the next, normals or not.
    assert np.allclose(lean.transform, full.transform, rtol=0, atol=1e-9)
    assert lean.fitness == pytest.approx(full.fitness, abs=1e-9)
    assert lean.rmse == pytest.approx(full.rmse, abs=1e-9)


def _orchard_rows(centre_y: float, rng: np.random.Generator) -> np.ndarray:
    """Points of trunks 1.5 m apart in rows 3.5 m apart, and the ground, within 12 m of
    (0, centre_y), in a frame centred there: every aisle looks like the next."""
    trunks = np.array([(x, y) for x in np.arange(-15, 15.1, 1.5) for y in np.arange(-17.5, 17.6, 3.5)])
    angle = rng.uniform(0, 2 * np.pi, (len(trunks), 120))
    height = rng.uniform(0, 2.5, (len(trunks), 120))
    bark = np.stack([
        trunks[:, :1] + 0.15 * np.cos(angle), trunks[:, 1:] + 0.15 * np.sin(angle), height,
    ], axis=-1).reshape(-1, 3)
    ground = np.column_stack([rng.uniform(-15, 15, (6000, 2)), np.zeros(6000)])
    points = np.vstack([bark, ground]) + rng.normal(0, 0.02, (len(bark) + len(ground), 3))
    points[:, 1] -= centre_y
    return points[np.linalg.norm(points[:, :2], axis=1) < 12.0]


def test_alignment_gives_up_after_its_first_stage_on_places_confirmed_too_far_apart() -> None:
    """The neighbouring aisle: odometry puts the places a row apart and the coarse stage fits
    them there. Refining that only to reject it is skipped; places within reach get every
    stage."""
    import open3d as o3d

    from slam.registration import align_clouds, prepare_cloud, too_far_apart

    rng = np.random.default_rng(8)
    ver = load_config("orchard").loops.verification
    src, tgt = prepare_cloud(_orchard_rows(3.5, rng), ver), prepare_cloud(_orchard_rows(0.0, rng), ver)
    beyond = ver.max_separation + ver.separation_margin
    a_row_apart = _pose(0.0, 3.5, 0.0)
    given_up = align_clouds(src, tgt, a_row_apart, ver, enough_after_first_stage=too_far_apart(beyond, ver.separation_margin))
    every_stage = align_clouds(src, tgt, a_row_apart, ver)
    reg = o3d.pipelines.registration
    first_stage = reg.registration_icp(
        src, tgt, float(ver.max_correspondence), a_row_apart, reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(relative_fitness=ver.convergence, relative_rmse=ver.convergence, max_iteration=20),
    )
    assert np.allclose(given_up.transform, first_stage.transformation, rtol=0, atol=1e-9)
    evaluation = reg.evaluate_registration(src, tgt, float(ver.inlier_distance), given_up.transform)
    assert given_up.fitness == pytest.approx(evaluation.fitness, abs=1e-12) and given_up.fitness > 0.5
    # The finer stages would have rejected it as well: the places stay a row apart.
    for result in (given_up, every_stage):
        assert np.linalg.norm(result.transform[:3, 3]) == pytest.approx(3.5, abs=0.2)
    # Within reach of a loop, the limit changes nothing.
    near = align_clouds(src, tgt, _pose(0.2, 0.4, 0.0), ver, enough_after_first_stage=too_far_apart(beyond, ver.separation_margin))
    near_every_stage = align_clouds(src, tgt, _pose(0.2, 0.4, 0.0), ver)
    assert np.linalg.norm(near.transform[:3, 3]) < 0.3
    assert np.allclose(near.transform, near_every_stage.transform, rtol=0, atol=1e-9)
