"""Which directions a scan's registration pins down, and what that means for the pose graph.

The GICP backend keeps each scan's registration Hessian ``H`` (6x6, rotation then translation,
in the scan's own frame: small_gicp perturbs ``T_target_source`` on the right). Its eigenvalues
say how sharply the residual rises when the pose moves along each direction. In a corridor the
translational eigenvalue along the corridor is one to two orders of magnitude below the others:
the scan fits almost as well one metre further on. Two uses follow:

- a per-scan report (``ScanConstraint``): the weakest translational direction in the map frame
  and whether the scan counts as degenerate (its weakest/strongest eigenvalue ratio under a
  threshold);
- the *shape* of the odometry uncertainty between keyframes (``OdometryUncertainty``): the
  configured isotropic sigmas hold in the best-constrained direction and are inflated along the
  weak ones by the eigenvalue ratio, so that a loop closure can stretch the trajectory along a
  corridor instead of fighting an odometry factor that is falsely confident there.

``H`` itself is not used as a covariance: it sums thousands of correlated correspondences and
would claim millimetres. Its eigenvalue *ratios* are what carry over.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ScanConstraint:
    """How well one scan's registration constrains translation."""

    eigenvalues: np.ndarray  # (3,) translational information eigenvalues, ascending
    weak_direction: np.ndarray  # (3,) unit vector of the weakest direction, map frame
    degenerate: bool

    @property
    def ratio(self) -> float:
        """Weakest over strongest translational eigenvalue (1 = isotropic, 0 = unconstrained)."""
        return float(self.eigenvalues[0] / self.eigenvalues[2]) if self.eigenvalues[2] > 0 else 0.0


def _symmetric(matrix: np.ndarray) -> np.ndarray:
    return 0.5 * (matrix + matrix.T)


def scan_constraint(information: np.ndarray, pose: np.ndarray, degenerate_ratio: float) -> ScanConstraint:
    """The translational constraint of a scan registered at ``pose`` with Hessian ``information``."""
    eigenvalues, vectors = np.linalg.eigh(_symmetric(np.asarray(information)[3:, 3:]))
    eigenvalues = np.maximum(eigenvalues, 0.0)
    weak = pose[:3, :3] @ vectors[:, 0]
    constraint = ScanConstraint(eigenvalues, weak, False)
    constraint.degenerate = constraint.ratio < degenerate_ratio
    return constraint


def _block_shape(block: np.ndarray, max_inflation: float) -> np.ndarray:
    """V diag(lambda_max / lambda, clipped to [1, max_inflation]) V^T of a 3x3 information block."""
    eigenvalues, vectors = np.linalg.eigh(_symmetric(block))
    strongest = eigenvalues[-1]
    if strongest <= 0:
        return np.eye(3)
    inflation = np.clip(strongest / np.maximum(eigenvalues, strongest / max_inflation), 1.0, max_inflation)
    return (vectors * inflation) @ vectors.T


def covariance_shape(information: np.ndarray, max_inflation: float) -> np.ndarray:
    """6x6 block-diagonal variance multipliers (>= 1) in the scan frame, rotation then translation.

    Rotation-translation coupling is left out: the eigenvalue ratios within each block are what
    the scene constrains, and the lever arms between blocks depend on the point cloud's extent
    in ways a between-factor cannot use reliably.
    """
    information = np.asarray(information)
    shape = np.zeros((6, 6))
    shape[:3, :3] = _block_shape(information[:3, :3], max_inflation)
    shape[3:, 3:] = _block_shape(information[3:, 3:], max_inflation)
    return shape


class OdometryUncertainty:
    """Collects the scans' covariance shapes between keyframes.

    ``add`` each registered scan in order; when a keyframe is made at a scan, ``take`` returns the
    mean shape of the scans since the previous keyframe, rotated into the new keyframe's frame
    (the frame GTSAM's ``BetweenFactorPose3`` measures its error in), or ``None`` when no scan
    in the interval had a Hessian (the KISS-ICP backend, the first scan).
    """

    def __init__(self, max_inflation: float) -> None:
        self.max_inflation = max_inflation
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []

    def add(self, pose: np.ndarray, information: np.ndarray | None) -> None:
        if information is not None:
            self._pending.append((pose[:3, :3].copy(), covariance_shape(information, self.max_inflation)))

    def take(self, keyframe_pose: np.ndarray) -> np.ndarray | None:
        pending, self._pending = self._pending, []
        if not pending:
            return None
        to_keyframe = keyframe_pose[:3, :3].T
        total = np.zeros((6, 6))
        for rotation, shape in pending:
            relative = to_keyframe @ rotation
            rotate = np.zeros((6, 6))
            rotate[:3, :3] = relative
            rotate[3:, 3:] = relative
            total += rotate @ shape @ rotate.T
        return _symmetric(total / len(pending))
