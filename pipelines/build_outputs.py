"""The table files `map build` writes beside the map (README.md, docs/report.md): ``loops.csv``,
``degeneracy.csv`` and ``loops_detail.json``, and the degeneracy part of ``summary.json``.

Stamps are written in seconds with nine decimals (exact nanoseconds); ``loops.csv`` and
``loops_detail.json`` hold one row per loop candidate, in the same order, which is how the
report joins them.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from slam.types import LoopEdge

DEGENERACY_COLUMNS = (
    "scan_index", "stamp", "eig_min", "eig_max", "weak_x", "weak_y", "weak_z", "degenerate",
)
LOOP_COLUMNS = (
    "query_id", "match_id", "query_stamp", "match_stamp", "distance", "yaw",
    "fitness", "rmse", "accepted", "reason",
)
LOOPS_DETAIL_FORMAT = "loopmap-loops-detail-1"
HEALTH_COLUMNS = (
    "scan_index", "stamp", "speed", "acceleration", "angular_acceleration", "velocity_jump", "degenerate",
    "inlier_share", "guess_deviation", "poor_fit",
)


def write_loops(path: Path, loops: Sequence[LoopEdge]) -> None:
    """``loops.csv``: every candidate with its scores, decision and reason (empty cells where
    a candidate was never verified)."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(LOOP_COLUMNS)
        for edge in loops:
            writer.writerow([
                edge.query_id, edge.match_id, f"{edge.query_stamp_ns * 1e-9:.9f}",
                f"{edge.match_stamp_ns * 1e-9:.9f}", f"{edge.distance:.5f}",
                "" if edge.yaw is None else f"{edge.yaw:.5f}",
                "" if np.isnan(edge.fitness) else f"{edge.fitness:.4f}",
                "" if np.isnan(edge.rmse) else f"{edge.rmse:.4f}",
                int(edge.accepted), edge.reason,
            ])


def write_degeneracy(path: Path, scan_indices: Sequence[int], stamps_ns: Sequence[int], constraints: Sequence) -> bool:
    """``degeneracy.csv``: per scan, how well its registration constrained translation
    (``constraints``: a ``slam.odometry.degeneracy.ScanConstraint`` or None per scan). Written
    only when some scan has one (the GICP backend); returns whether it was."""
    if not any(c is not None for c in constraints):
        return False
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(DEGENERACY_COLUMNS)
        for index, stamp, constraint in zip(scan_indices, stamps_ns, constraints):
            if constraint is None:
                continue
            writer.writerow([
                index, f"{stamp * 1e-9:.9f}", f"{constraint.eigenvalues[0]:.6g}",
                f"{constraint.eigenvalues[2]:.6g}", *(f"{v:.4f}" for v in constraint.weak_direction),
                int(constraint.degenerate),
            ])
    return True


def degeneracy_summary(constraints: Sequence, threshold_ratio: float) -> dict | None:
    """summary.json's ``degeneracy``: how many scans were analysed and flagged; None when no
    scan has a constraint."""
    constraints = [c for c in constraints if c is not None]
    if not constraints:
        return None
    ratios = np.array([c.ratio for c in constraints])
    return {
        "scans_analysed": len(constraints),
        "degenerate_scans": int(sum(c.degenerate for c in constraints)),
        "degenerate_share": round(float(np.mean([c.degenerate for c in constraints])), 4),
        "median_ratio": round(float(np.median(ratios)), 5),
        "threshold_ratio": threshold_ratio,
    }


def write_loop_details(path: Path, loops: Sequence[LoopEdge], loop_weights: Sequence[float]) -> None:
    """``loops_detail.json``: what the report needs beyond loops.csv, row for row: the
    measured relative pose of each verified candidate (match <- query, TUM order
    ``x y z qx qy qz qw``) and the graph's weight of each accepted loop (``loop_weights``, in
    the order of the accepted loops; GNC: near 0 = overruled by the graph)."""
    from slam.trajectory import poses_to_tum_rows

    weights = iter(loop_weights)
    rows = []
    for edge in loops:
        measured = None
        if not np.isnan(edge.fitness):
            measured = [round(float(v), 9) for v in poses_to_tum_rows([0], edge.transform[None])[0, 1:]]
        weight = next(weights, 1.0) if edge.accepted else None
        rows.append({"query_id": edge.query_id, "match_id": edge.match_id, "measured": measured, "graph_weight": weight})
    path.write_text(json.dumps({"format": LOOPS_DETAIL_FORMAT, "loops": rows}) + "\n")


def write_health(path: Path, scan_indices: Sequence[int], stamps_ns: Sequence[int], health) -> None:
    """``health.csv``: per scan, the odometry's speed (m/s), its jump in velocity (m/s^2,
    rad/s^2), the registration's inlier share and its deviation from the constant-velocity
    prediction (m; empty where not measured), and the flags ``slam.health.assess_odometry``
    raised."""

    def optional(values, k: int) -> str:
        return "" if values is None or not np.isfinite(values[k]) else f"{values[k]:.4f}"

    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(HEALTH_COLUMNS)
        for k, (index, stamp) in enumerate(zip(scan_indices, stamps_ns)):
            writer.writerow([
                index, f"{stamp * 1e-9:.9f}", f"{health.speed[k]:.4f}", f"{health.acceleration[k]:.4f}",
                f"{health.angular_acceleration[k]:.4f}", int(health.velocity_jump[k]), int(health.degenerate[k]),
                optional(health.inlier_share, k), optional(health.guess_deviation, k),
                int(health.poor_fit[k]) if health.poor_fit is not None else 0,
            ])
