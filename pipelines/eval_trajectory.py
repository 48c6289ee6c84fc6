"""`map eval-trajectory`: ATE and RPE of one trajectory file against another.

Both files may be TUM (``t x y z qx qy qz qw``) or KITTI (12 numbers a line, stamps from a
``times.txt`` beside the file or else the pose index); poses are associated by timestamp
within a tolerance. The metrics are ``slam.evaluation``'s.
"""

from __future__ import annotations

from pathlib import Path

from slam.errors import InputError


def evaluate_files(
    estimate: Path, ground_truth: Path, align: str = "se3", tolerance_s: float = 0.02,
    lengths_m: tuple[float, ...] = (10.0, 100.0),
) -> dict:
    """The evaluation as plain numbers (see ``TrajectoryEvaluation.as_dict``)."""
    from slam.evaluation import evaluate_trajectory
    from slam.trajectory import read_trajectory

    if not tolerance_s >= 0:  # NaN too
        raise InputError(f"--tolerance must be 0 s or more, not {tolerance_s}")
    est, gt = read_trajectory(estimate), read_trajectory(ground_truth)
    try:
        evaluation = evaluate_trajectory(est, gt, align=align, tolerance_s=tolerance_s, lengths_m=lengths_m)
    except ValueError as exc:
        raise InputError(f"{estimate} against {ground_truth}: {exc}") from None
    result = {"estimate": str(estimate), "ground_truth": str(ground_truth), "tolerance_s": tolerance_s}
    result.update(evaluation.as_dict())
    result["estimate_poses"], result["ground_truth_poses"] = len(est[0]), len(gt[0])
    return result


def format_evaluation(result: dict) -> str:
    """A few aligned lines for a person."""

    def value(number: float | None, digits: int, unit: str) -> str:
        return "n/a" if number is None else f"{number:.{digits}f} {unit}"

    lines = [
        f"estimate      {result['estimate']} ({result['estimate_poses']} poses)",
        f"ground truth  {result['ground_truth']} ({result['ground_truth_poses']} poses, "
        f"{value(result['gt_length_m'], 1, 'm')} path)",
        f"matched       {result['matched']} poses within {result['tolerance_s']} s; alignment {result['align']}"
        + (f" (scale {result['scale']:.4f})" if result["align"] == "sim3" else ""),
        f"ATE           rmse {value(result['ate_rmse_m'], 4, 'm')}  mean {value(result['ate_mean_m'], 4, 'm')}  "
        f"max {value(result['ate_max_m'], 4, 'm')}",
    ]
    for segment in result["rpe"]:
        if segment["pairs"] == 0:
            lines.append(f"RPE {segment['length_m']:>5g} m   n/a (path shorter than the segment)")
        else:
            lines.append(
                f"RPE {segment['length_m']:>5g} m   translation {segment['translation_percent']:.3f} %  "
                f"rotation {segment['rotation_deg_per_m']:.5f} deg/m  ({segment['pairs']} segments)"
            )
    return "\n".join(lines)
