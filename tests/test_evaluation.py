"""ATE / RPE on trajectories with known perturbations, trajectory files, `map eval-trajectory`."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import run_map

from slam.errors import InputError
from slam.evaluation import absolute_trajectory_error, associate, evaluate_trajectory, relative_pose_error
from slam.geometry import yaw_rotation
from slam.trajectory import read_kitti, read_trajectory, read_tum, write_tum

STEP_M = 0.5  # exact in binary: path distances are exact, so segments are exactly 10 / 100 m


def _straight(count: int = 401) -> tuple[np.ndarray, np.ndarray]:
    """Poses every 0.5 m along x (200 m), stamps every 0.1 s."""
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, 0, 3] = STEP_M * np.arange(count)
    return np.arange(count, dtype=np.int64) * 100_000_000, poses


def _rigidly_moved(poses: np.ndarray) -> np.ndarray:
    move = yaw_rotation(0.7)
    move[:3, 3] = [5.0, -3.0, 1.0]
    return move @ poses


def test_a_scale_drift_of_two_percent_reads_two_percent() -> None:
    stamps, truth = _straight()
    drifted = truth.copy()
    drifted[:, :3, 3] *= 1.02
    distance = STEP_M * np.arange(len(truth))
    for align in ("none", "se3"):
        rpe = evaluate_trajectory((stamps, drifted), (stamps, truth), align=align).rpe
        assert [s.length_m for s in rpe] == [10.0, 100.0]
        for segment in rpe:
            assert segment.translation_percent == pytest.approx(2.0, abs=1e-9)
            assert segment.rotation_deg_per_m == pytest.approx(0.0, abs=1e-9)
        assert rpe[0].pairs == len(truth) - 20 and rpe[1].pairs == len(truth) - 200
    # Without alignment the error grows with distance; a rigid alignment can only centre it.
    none = absolute_trajectory_error((stamps, drifted), (stamps, truth), align="none")
    assert none.rmse == pytest.approx(np.sqrt(np.mean((0.02 * distance) ** 2)))
    assert none.max == pytest.approx(0.02 * distance[-1])
    se3 = absolute_trajectory_error((stamps, drifted), (stamps, truth), align="se3")
    assert se3.rmse == pytest.approx(0.02 * distance.std())
    # A similarity alignment removes a pure scale error and reports the scale.
    sim3 = evaluate_trajectory((stamps, drifted), (stamps, truth), align="sim3")
    assert sim3.ate.rmse == pytest.approx(0.0, abs=1e-9)
    assert sim3.ate.scale == pytest.approx(1 / 1.02)
    assert sim3.rpe[0].translation_percent == pytest.approx(0.0, abs=1e-7)


def test_a_rigid_offset_is_removed_by_alignment_and_invisible_to_rpe() -> None:
    stamps, truth = _straight()
    offset = truth.copy()
    offset[:, 1, 3] += 0.3
    assert absolute_trajectory_error((stamps, offset), (stamps, truth), align="none").rmse == pytest.approx(0.3)
    moved = _rigidly_moved(truth)
    unaligned = absolute_trajectory_error((stamps, moved), (stamps, truth), align="none")
    assert unaligned.rmse > 5.0
    for align in ("se3", "sim3"):
        result = evaluate_trajectory((stamps, moved), (stamps, truth), align=align)
        assert result.ate.rmse == pytest.approx(0.0, abs=1e-9)
        assert result.ate.scale == pytest.approx(1.0)
    # Relative motion does not see where the trajectory sits.
    for segment in evaluate_trajectory((stamps, moved), (stamps, truth), align="none").rpe:
        assert segment.translation_percent == pytest.approx(0.0, abs=1e-9)
        assert segment.rotation_deg_per_m == pytest.approx(0.0, abs=1e-9)


def test_a_heading_drift_reads_its_rate_in_degrees_per_metre() -> None:
    stamps, truth = _straight()
    turn = np.radians(0.05)  # per 0.5 m step -> 0.1 deg/m
    step = yaw_rotation(turn)
    step[0, 3] = STEP_M
    drifted = [np.eye(4)]
    for _ in range(len(truth) - 1):
        drifted.append(drifted[-1] @ step)
    rpe = relative_pose_error(np.stack(drifted), truth)
    for segment in rpe:
        assert segment.rotation_deg_per_m == pytest.approx(0.1, rel=1e-9)
        assert segment.translation_percent > 0


def test_a_segment_longer_than_the_path_has_no_rpe() -> None:
    stamps, truth = _straight(101)  # 50 m
    rpe = evaluate_trajectory((stamps, truth), (stamps, truth)).rpe
    assert rpe[0].pairs == 81 and rpe[1].pairs == 0
    assert np.isnan(rpe[1].translation_percent)
    as_dict = evaluate_trajectory((stamps, truth), (stamps, truth)).as_dict()
    assert as_dict["rpe"][1]["translation_percent"] is None
    json.dumps(as_dict)


def test_association_respects_the_tolerance() -> None:
    stamps, truth = _straight()
    late = stamps + 5_000_000  # 5 ms
    est_idx, gt_idx = associate(late[::2], stamps, tolerance_s=0.02)
    assert np.array_equal(est_idx, np.arange(len(late[::2]))) and np.array_equal(gt_idx, np.arange(0, len(stamps), 2))
    assert len(associate(late, stamps, tolerance_s=0.001)[0]) == 0
    with pytest.raises(ValueError, match="match in time"):
        evaluate_trajectory((late, truth), (stamps, truth), tolerance_s=0.001)
    with pytest.raises(ValueError, match="alignment"):
        evaluate_trajectory((stamps, truth), (stamps, truth), align="affine")


def _write_kitti(path: Path, poses: np.ndarray) -> None:
    np.savetxt(path, poses[:, :3, :].reshape(len(poses), 12), fmt="%.9f")


def test_kitti_and_tum_files_are_told_apart(tmp_path: Path) -> None:
    stamps, truth = _straight(50)
    truth = _rigidly_moved(truth)
    _write_kitti(tmp_path / "poses.txt", truth)
    kitti_stamps, kitti_poses = read_trajectory(tmp_path / "poses.txt")
    assert np.allclose(kitti_poses, truth, atol=1e-8)
    assert np.array_equal(kitti_stamps, np.arange(50) * 10**9)  # no times.txt: the index
    np.savetxt(tmp_path / "times.txt", stamps * 1e-9)
    assert np.array_equal(read_kitti(tmp_path / "poses.txt")[0], stamps)
    write_tum(tmp_path / "poses.tum", stamps, truth)
    tum_stamps, tum_poses = read_trajectory(tmp_path / "poses.tum")
    assert np.array_equal(tum_stamps, stamps) and np.allclose(tum_poses, truth, atol=1e-8)
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(InputError, match="neither TUM"):
        read_trajectory(tmp_path / "bad.txt")


def test_eval_trajectory_prints_the_known_numbers(tmp_path: Path) -> None:
    stamps, truth = _straight()
    drifted = truth.copy()
    drifted[:, :3, 3] *= 1.02
    write_tum(tmp_path / "gt.tum", stamps, truth)
    write_tum(tmp_path / "est.tum", stamps, _rigidly_moved(drifted))
    result = run_map("eval-trajectory", str(tmp_path / "est.tum"), str(tmp_path / "gt.tum"), "--json")
    assert result.returncode == 0, result.stderr
    numbers = json.loads(result.stdout)
    assert numbers["matched"] == len(stamps) and numbers["align"] == "se3"
    distance = STEP_M * np.arange(len(stamps))
    assert numbers["ate_rmse_m"] == pytest.approx(0.02 * distance.std(), abs=1e-4)
    assert [s["translation_percent"] for s in numbers["rpe"]] == pytest.approx([2.0, 2.0], abs=1e-3)
    sim3 = json.loads(run_map("eval-trajectory", str(tmp_path / "est.tum"), str(tmp_path / "gt.tum"),
                              "--json", "--align", "sim3").stdout)
    assert sim3["ate_rmse_m"] == pytest.approx(0.0, abs=1e-5) and sim3["scale"] == pytest.approx(1 / 1.02, abs=1e-5)
    # KITTI pose files (no stamps) associate pose by pose.
    _write_kitti(tmp_path / "gt_kitti.txt", truth)
    _write_kitti(tmp_path / "est_kitti.txt", drifted)
    text = run_map("eval-trajectory", str(tmp_path / "est_kitti.txt"), str(tmp_path / "gt_kitti.txt"), "--align", "none")
    assert text.returncode == 0, text.stderr
    assert "translation 2.000 %" in text.stdout and f"{len(stamps)} poses" in text.stdout
    # Bad input: one line, exit 2.
    write_tum(tmp_path / "late.tum", stamps + 50_000_000, drifted)  # 50 ms off every ground-truth stamp
    shifted = run_map("eval-trajectory", str(tmp_path / "late.tum"), str(tmp_path / "gt.tum"))
    assert shifted.returncode == 2 and shifted.stderr.startswith("error: ") and "match in time" in shifted.stderr
    missing = run_map("eval-trajectory", str(tmp_path / "nope.tum"), str(tmp_path / "gt.tum"))
    assert missing.returncode == 2 and "nope.tum" in missing.stderr and "Traceback" not in missing.stderr


def test_numbers_agree_with_evo_on_a_real_trajectory(real_data: Path, tmp_path: Path) -> None:
    """Outside cross-check (evo is GPL: used only when installed, never vendored)."""
    evo_ape = shutil.which("evo_ape")
    if evo_ape is None:
        pytest.skip("evo is not installed (optional cross-check: pip install evo in another venv)")
    reference = real_data / "balm_ouster" / "reference_lio_tum.txt"
    stamps, poses = read_tum(reference)
    # A perturbed copy of the real trajectory: 1 % scale drift plus a rigid move.
    perturbed = poses.copy()
    perturbed[:, :3, 3] *= 1.01
    write_tum(tmp_path / "est.tum", stamps, _rigidly_moved(perturbed))
    import zipfile

    def evo(tool: str, *args: str) -> dict:
        archive_path = tmp_path / "evo.zip"
        archive_path.unlink(missing_ok=True)
        result = subprocess.run(
            [str(Path(evo_ape).with_name(tool)), "tum", str(reference), str(tmp_path / "est.tum"), *args,
             "--save_results", str(archive_path)],
            capture_output=True, text=True, timeout=120,
        )
        assert result.returncode == 0, result.stderr
        with zipfile.ZipFile(archive_path) as archive:
            return json.loads(archive.read("stats.json"))

    estimate = read_tum(tmp_path / "est.tum")
    for flag, align in (("-a", "se3"), ("-as", "sim3")):
        ours = absolute_trajectory_error(estimate, (stamps, poses), align=align).rmse
        assert ours == pytest.approx(evo("evo_ape", flag)["rmse"], rel=1e-4, abs=1e-6)
    # evo pairs each pose with the one nearest 10 m on (within 10 %), the KITTI way here is the
    # first at 10 m or more: the means differ by the choice of pairs only.
    ours = evaluate_trajectory(estimate, (stamps, poses)).rpe[0]
    theirs = evo("evo_rpe", "-d", "10", "-u", "m", "--all_pairs", "--pairs_from_reference", "-r", "trans_part")
    assert ours.translation_percent == pytest.approx(100 * theirs["mean"] / 10, rel=0.05)


def _spinning_walk() -> tuple[np.ndarray, np.ndarray]:
    """Walking along x at 1 m/s for 100 s while turning at 3.6 deg/s, poses every 0.5 s:
    linear in position and in yaw, so interpolation between the poses is exact."""
    stamps = np.arange(201, dtype=np.int64) * 500_000_000
    poses = np.array([yaw_rotation(np.radians(3.6 * 0.5 * i)) for i in range(len(stamps))])
    poses[:, 0, 3] = 0.5 * np.arange(len(stamps))
    return stamps, poses


def test_a_loop_is_wrong_when_its_measurement_misses_the_truth_by_half_a_metre_or_two_degrees() -> None:
    from slam.evaluation import loop_errors, wrong_loops

    stamps, poses = _spinning_walk()
    truth = (stamps, poses)
    # Query at 60.25 s (between two truth poses: interpolated), match at 30 s.
    query_ns, match_ns = 60_250_000_000, 30_000_000_000
    query = yaw_rotation(np.radians(3.6 * 60.25))
    query[0, 3] = 60.25
    true_relative = np.linalg.inv(poses[60]) @ query

    def off(dx: float, dyaw_deg: float) -> np.ndarray:
        nudge = yaw_rotation(np.radians(dyaw_deg))
        nudge[0, 3] = dx
        return true_relative @ nudge

    loops = [
        (query_ns, match_ns, true_relative),  # exact
        (query_ns, match_ns, off(0.45, 1.8)),  # within both bounds
        (query_ns, match_ns, off(0.55, 0.0)),  # translation over
        (query_ns, match_ns, off(0.0, 2.5)),  # rotation over
        (query_ns, match_ns, np.linalg.inv(true_relative)),  # match and query swapped
    ]
    errors = loop_errors(loops, truth)
    assert [e.wrong() for e in errors] == [False, False, True, True, True]
    assert errors[0].translation_error_m == pytest.approx(0.0, abs=1e-9)
    assert errors[0].rotation_error_deg == pytest.approx(0.0, abs=1e-5)
    assert errors[1].translation_error_m == pytest.approx(0.45, abs=1e-9)
    assert errors[3].rotation_error_deg == pytest.approx(2.5, abs=1e-6)
    assert all(e.separation_m == pytest.approx(30.25, abs=1e-9) for e in errors)
    assert wrong_loops(errors) == errors[2:]
    assert wrong_loops(errors, max_translation_m=1.0, max_rotation_deg=3.0) == [errors[4]]
