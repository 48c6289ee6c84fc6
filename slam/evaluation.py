"""Trajectory error metrics (ATE after alignment), implemented here rather than taken from
evo (GPL); results agree with ``evo_ape tum GT EST -a``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TrajectoryError:
    rmse: float
    mean: float
    max: float
    matched: int
    alignment: np.ndarray  # (4,4) applied to the estimate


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
        scale = float(np.trace(np.diag(d) @ sign) / variance)
    transform = np.eye(4)
    transform[:3, :3] = scale * rotation
    transform[:3, 3] = mu_t - scale * rotation @ mu_s
    return transform


def absolute_trajectory_error(
    est: tuple[np.ndarray, np.ndarray],
    gt: tuple[np.ndarray, np.ndarray],
    align: str = "se3",
    tolerance_s: float = 0.02,
) -> TrajectoryError:
    """ATE of the translation part after ``align`` in {"se3", "sim3", "none"}."""
    est_idx, gt_idx = associate(est[0], gt[0], tolerance_s)
    if len(est_idx) < 3:
        raise ValueError(f"only {len(est_idx)} poses match in time: cannot evaluate")
    est_xyz = est[1][est_idx, :3, 3]
    gt_xyz = gt[1][gt_idx, :3, 3]
    transform = np.eye(4) if align == "none" else umeyama(est_xyz, gt_xyz, with_scale=align == "sim3")
    aligned = est_xyz @ transform[:3, :3].T + transform[:3, 3]
    errors = np.linalg.norm(aligned - gt_xyz, axis=1)
    return TrajectoryError(
        rmse=float(np.sqrt(np.mean(errors**2))), mean=float(errors.mean()), max=float(errors.max()),
        matched=len(errors), alignment=transform,
    )
