"""Trajectory error metrics, implemented here rather than taken from evo (GPL).

- ATE: translation error of every time-associated pose after aligning the estimate to the
  ground truth (Umeyama 1991: ``se3`` rigid, ``sim3`` with scale, or ``none``); agrees with
  ``evo_ape tum GT EST -a`` (``-as`` for sim3).
- RPE: KITTI odometry benchmark style. From every pose, the first pose at least ``L`` metres
  further along the ground-truth path; the error of the estimate's relative motion against
  the true one, divided by ``L``: translation in % and rotation in deg/m, averaged over all
  such pairs, for ``L`` = 10 m and 100 m by default.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

ALIGNMENTS = ("se3", "sim3", "none")
Trajectory = tuple[np.ndarray, np.ndarray]  # (stamps_ns (K,) int64, poses (K,4,4))


@dataclass
class TrajectoryError:
    rmse: float
    mean: float
    max: float
    matched: int
    alignment: np.ndarray  # (4,4) applied to the estimate (scale folded into the rotation for sim3)
    scale: float = 1.0
    errors: np.ndarray = field(default_factory=lambda: np.empty(0))  # per matched pose (m)
    est_indices: np.ndarray = field(default_factory=lambda: np.empty(0, int))
    gt_indices: np.ndarray = field(default_factory=lambda: np.empty(0, int))


@dataclass
class SegmentError:
    """RPE over path segments of one length (KITTI style)."""

    length_m: float
    pairs: int  # 0 when the path is shorter than the segment: the errors are then NaN
    translation_percent: float
    rotation_deg_per_m: float


@dataclass
class TrajectoryEvaluation:
    align: str
    ate: TrajectoryError
    rpe: list[SegmentError]
    gt_length_m: float

    def as_dict(self) -> dict:
        """Plain numbers (JSON-ready; NaN becomes None)."""

        def number(value: float, digits: int) -> float | None:
            return None if not np.isfinite(value) else round(float(value), digits)

        return {
            "align": self.align,
            "matched": self.ate.matched,
            "scale": number(self.ate.scale, 6),
            "gt_length_m": number(self.gt_length_m, 3),
            "ate_rmse_m": number(self.ate.rmse, 5),
            "ate_mean_m": number(self.ate.mean, 5),
            "ate_max_m": number(self.ate.max, 5),
            "rpe": [
                {
                    "length_m": segment.length_m, "pairs": segment.pairs,
                    "translation_percent": number(segment.translation_percent, 4),
                    "rotation_deg_per_m": number(segment.rotation_deg_per_m, 6),
                }
                for segment in self.rpe
            ],
        }


def associate(
    est_stamps_ns: np.ndarray, gt_stamps_ns: np.ndarray, tolerance_s: float = 0.02
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (est, gt) whose stamps are nearest within the tolerance."""
    gt_stamps = np.asarray(gt_stamps_ns, dtype=np.int64)
    order = np.argsort(gt_stamps)
    sorted_gt = gt_stamps[order]
    est = np.asarray(est_stamps_ns, dtype=np.int64)
    right = np.clip(np.searchsorted(sorted_gt, est), 1, len(sorted_gt) - 1) if len(sorted_gt) > 1 else np.zeros(len(est), int)
    left = np.maximum(right - 1, 0)
    pick = np.where(np.abs(sorted_gt[left] - est) <= np.abs(sorted_gt[right] - est), left, right)
    close = np.abs(sorted_gt[pick] - est) <= tolerance_s * 1e9
    return np.nonzero(close)[0], order[pick[close]]


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = False) -> np.ndarray:
    """(4,4) similarity/rigid transform minimising ||target - T(source)|| (Umeyama 1991)."""
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    cov = (target - mu_t).T @ (source - mu_s) / len(source)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1
    rotation = u @ sign @ vt
    scale = 1.0
    if with_scale:
        variance = ((source - mu_s) ** 2).sum() / len(source)
        scale = float(np.trace(np.diag(d) @ sign) / variance) if variance > 0 else 0.0
        if not scale > 0:  # a trajectory standing still (either one) has no scale to find
            raise ValueError("a sim3 alignment needs both trajectories to move; one stands still")
    transform = np.eye(4)
    transform[:3, :3] = scale * rotation
    transform[:3, 3] = mu_t - scale * rotation @ mu_s
    return transform


def _check_align(align: str) -> None:
    if align not in ALIGNMENTS:
        raise ValueError(f"unknown alignment {align!r}: choose one of {', '.join(ALIGNMENTS)}")


def _matched(est: Trajectory, gt: Trajectory, tolerance_s: float) -> tuple[np.ndarray, np.ndarray]:
    est_idx, gt_idx = associate(est[0], gt[0], tolerance_s)
    if len(est_idx) < 3:
        raise ValueError(
            f"only {len(est_idx)} poses match in time within {tolerance_s} s: cannot evaluate"
        )
    return est_idx, gt_idx


def absolute_trajectory_error(
    est: Trajectory,
    gt: Trajectory,
    align: str = "se3",
    tolerance_s: float = 0.02,
) -> TrajectoryError:
    """ATE of the translation part after ``align`` in {"se3", "sim3", "none"}."""
    _check_align(align)
    est_idx, gt_idx = _matched(est, gt, tolerance_s)
    est_xyz = est[1][est_idx, :3, 3]
    gt_xyz = gt[1][gt_idx, :3, 3]
    transform = np.eye(4) if align == "none" else umeyama(est_xyz, gt_xyz, with_scale=align == "sim3")
    aligned = est_xyz @ transform[:3, :3].T + transform[:3, 3]
    errors = np.linalg.norm(aligned - gt_xyz, axis=1)
    return TrajectoryError(
        rmse=float(np.sqrt(np.mean(errors**2))), mean=float(errors.mean()), max=float(errors.max()),
        matched=len(errors), alignment=transform, scale=float(np.cbrt(np.linalg.det(transform[:3, :3]))),
        errors=errors, est_indices=est_idx, gt_indices=gt_idx,
    )


def path_distances(poses: np.ndarray) -> np.ndarray:
    """(K,) distance travelled along the positions of ``poses`` up to each one (0 at the first)."""
    steps = np.linalg.norm(np.diff(np.asarray(poses)[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def relative_pose_error(
    est_poses: np.ndarray,
    gt_poses: np.ndarray,
    lengths_m: Sequence[float] = (10.0, 100.0),
    step: int = 1,
) -> list[SegmentError]:
    """KITTI-style RPE of pose-to-pose associated trajectories (same length, same order).

    Segments start at every ``step``-th pose and end at the first pose whose ground-truth
    path distance is at least ``length`` further; the error is divided by the nominal
    length, as the KITTI devkit does. Rigid alignment cannot change it (it cancels in the
    relative motion); a sim3 scale must be applied to ``est_poses`` before.
    """
    est_poses, gt_poses = np.asarray(est_poses), np.asarray(gt_poses)
    if est_poses.shape != gt_poses.shape:
        raise ValueError("relative_pose_error needs associated trajectories of equal length")
    distances = path_distances(gt_poses)
    starts = np.arange(0, len(gt_poses), max(int(step), 1))
    results = []
    for length in lengths_m:
        ends = np.searchsorted(distances, distances[starts] + length, side="left")
        valid = ends < len(gt_poses)
        first, last = starts[valid], ends[valid]
        if not len(first):
            results.append(SegmentError(float(length), 0, float("nan"), float("nan")))
            continue
        gt_motion = np.linalg.inv(gt_poses[first]) @ gt_poses[last]
        est_motion = np.linalg.inv(est_poses[first]) @ est_poses[last]
        error = np.linalg.inv(gt_motion) @ est_motion
        translation = np.linalg.norm(error[:, :3, 3], axis=1)
        cos = (np.trace(error[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0
        rotation = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        results.append(SegmentError(
            float(length), int(len(first)),
            float(translation.mean() / length * 100.0), float(rotation.mean() / length),
        ))
    return results


def apply_alignment(poses: np.ndarray, alignment: np.ndarray) -> np.ndarray:
    """Poses moved by an alignment from ``absolute_trajectory_error`` (a sim3 scale scales
    the positions; rotations stay orthonormal)."""
    scale = float(np.cbrt(np.linalg.det(alignment[:3, :3])))
    rotation = alignment[:3, :3] / scale
    out = np.array(poses, dtype=np.float64, copy=True)
    out[:, :3, :3] = rotation @ out[:, :3, :3]
    out[:, :3, 3] = out[:, :3, 3] @ alignment[:3, :3].T + alignment[:3, 3]
    return out


def evaluate_trajectory(
    est: Trajectory,
    gt: Trajectory,
    align: str = "se3",
    tolerance_s: float = 0.02,
    lengths_m: Sequence[float] = (10.0, 100.0),
) -> TrajectoryEvaluation:
    """ATE and RPE of ``est`` against ``gt``, associated by timestamp within the tolerance."""
    ate = absolute_trajectory_error(est, gt, align=align, tolerance_s=tolerance_s)
    aligned = apply_alignment(est[1][ate.est_indices], ate.alignment)
    truth = gt[1][ate.gt_indices]
    rpe = relative_pose_error(aligned, truth, lengths_m)
    return TrajectoryEvaluation(align, ate, rpe, float(path_distances(truth)[-1]))


# Issue 22's bound for a *wrong* loop: however close the two places are, a measured relative
# pose this far from the true one bends the graph by more than the odometry errs between loops.
WRONG_LOOP_M = 0.5
WRONG_LOOP_DEG = 2.0


@dataclass
class LoopError:
    """How far one loop's measured relative pose lies from the ground truth's."""

    query_stamp_ns: int
    match_stamp_ns: int
    separation_m: float  # distance between the two places in the truth
    translation_error_m: float
    rotation_error_deg: float

    def wrong(self, max_translation_m: float = WRONG_LOOP_M, max_rotation_deg: float = WRONG_LOOP_DEG) -> bool:
        return self.translation_error_m > max_translation_m or self.rotation_error_deg > max_rotation_deg


def loop_errors(loops: Sequence[tuple[int, int, np.ndarray]], gt: Trajectory) -> list[LoopError]:
    """Each loop ``(query_stamp_ns, match_stamp_ns, measured)`` against the truth.

    ``measured`` is the loop's relative pose as a (4,4) ``inv(X_match) @ X_query`` (what
    loops_detail.json's ``measured`` and the graph's loop factors hold). The true one comes from
    ``gt`` interpolated at both stamps (clamped at its ends); the error is
    ``inv(true) @ measured``: its translation norm and rotation angle.
    """
    from slam.geometry import interpolate_poses, rotation_angle

    stamps, poses = gt
    origin = int(stamps[0])
    seconds = (np.asarray(stamps, dtype=np.int64) - origin) * 1e-9
    errors = []
    for query_ns, match_ns, measured in loops:
        query, match = interpolate_poses(seconds, poses, (np.array([query_ns, match_ns], dtype=np.int64) - origin) * 1e-9)
        true_relative = np.linalg.inv(match) @ query
        error = np.linalg.inv(true_relative) @ np.asarray(measured, dtype=np.float64)
        errors.append(LoopError(
            int(query_ns), int(match_ns), float(np.linalg.norm(true_relative[:3, 3])),
            float(np.linalg.norm(error[:3, 3])), float(np.degrees(rotation_angle(error))),
        ))
    return errors


def wrong_loops(
    errors: Sequence[LoopError], max_translation_m: float = WRONG_LOOP_M, max_rotation_deg: float = WRONG_LOOP_DEG
) -> list[LoopError]:
    """The loops whose measurement misses the truth by more than either bound."""
    return [e for e in errors if e.wrong(max_translation_m, max_rotation_deg)]


# An accepted loop whose two keyframes lie farther apart than this in the ground truth joins
# places that are not the same: a false loop (the report's label, the build's count).
FALSE_LOOP_M = 3.0


def false_loops(loops: Sequence, gt: Trajectory, threshold_m: float = FALSE_LOOP_M) -> int:
    """How many accepted ``slam.types.LoopEdge`` s join keyframes more than ``threshold_m``
    apart in ``gt`` (interpolated at the two stamps, clamped at its ends)."""
    from slam.geometry import interpolate_poses

    gt_stamps, gt_poses = gt
    origin = gt_stamps[0]
    count = 0
    for edge in loops:
        if not edge.accepted:
            continue
        a, b = interpolate_poses(
            (gt_stamps - origin) * 1e-9, gt_poses,
            (np.array([edge.query_stamp_ns, edge.match_stamp_ns]) - origin) * 1e-9,
        )
        count += int(np.linalg.norm(a[:3, 3] - b[:3, 3]) > threshold_m)
    return count


def build_errors(stamps_ns: np.ndarray, trajectories: dict[str, np.ndarray], loops: Sequence, gt: Trajectory) -> dict:
    """summary.json's ``ground_truth`` of a build: the ATE RMSE and maximum (m, SE(3)-aligned)
    of each of ``trajectories`` (name -> (K,4,4) poses at ``stamps_ns``) and the false loops."""
    result = {}
    for name, poses in trajectories.items():
        error = absolute_trajectory_error((stamps_ns, poses), gt)
        result[f"{name}_ate_rmse_m"] = round(error.rmse, 4)
        result[f"{name}_ate_max_m"] = round(error.max, 4)
    result["false_loops"] = false_loops(loops, gt)
    return result
