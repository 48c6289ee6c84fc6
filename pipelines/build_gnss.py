"""`map build`'s GNSS and floor steps (docs/gnss.md): the priors of the pose graph, and the
georeferenced outputs (summary.json ``gnss`` / ``georeference``, trajectory.geojson).

Without a NavSatFix topic (or with ``gnss.enabled: false``) and with ``graph.floor: off``
nothing here adds anything: the build is the one it was before.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slam.config import LoopmapConfig
from slam.graph import FloorPlane, PositionPriors


@dataclass
class GraphPriors:
    """What the build's graph gets besides odometry and loops."""

    positions: PositionPriors | None = None
    floor: list[FloorPlane] = field(default_factory=list)
    setup: object | None = None  # slam.gnss.GnssSetup
    warning: str | None = None  # why the bag's fixes are unused
    warnings: list[str] = field(default_factory=list)  # for summary.json's warnings (and the report's)


def graph_priors(config: LoopmapConfig, fixes, scan_stamps, scan_poses, keyframes, keyframe_poses,
                 odometry_shapes, segments=()) -> GraphPriors:
    """The GNSS priors (screened for outliers against the odometry) and the floor planes."""
    priors = GraphPriors()
    if config.graph.floor == "flat":
        from slam.floor import MIN_AGREEING, floor_planes

        priors.floor = floor_planes(keyframes, keyframe_poses, segments, config.graph)
        if not priors.floor:
            priors.warnings.append(f"graph.floor is flat but fewer than {MIN_AGREEING} keyframes, or than half of the "
                                   "keyframes, agree on one floor plane: no floor factors")
    elif config.graph.floor == "terrain":
        from slam.terrain import terrain_planes

        priors.floor = terrain_planes(keyframes, keyframe_poses, segments, config.graph)
        if not priors.floor:
            priors.warnings.append("graph.floor is terrain but too few keyframes pass over a common patch of ground "
                                   "and agree on it: no terrain factors")
    if fixes is None:
        return priors
    from slam.gnss import gnss_priors, screen_outliers

    keyframe_stamps = np.array([kf.stamp_ns for kf in keyframes])
    setup, why_not = gnss_priors(fixes, config.gnss, np.asarray(scan_stamps), np.asarray(scan_poses),
                                 keyframe_stamps, keyframe_poses)
    if setup is None:
        priors.warning = why_not
        priors.warnings.append(why_not)
        return priors
    screen_outliers(setup, keyframe_poses, odometry_shapes, config.gnss, config.graph, config.loops.verification)
    if setup.outliers:
        first = setup.fixes.stamps_ns[0]
        listed = ", ".join(f"{(o['stamp_ns'] - first) * 1e-9:.1f}" for o in setup.outliers[:12])
        more = f" and {len(setup.outliers) - 12} more" if len(setup.outliers) > 12 else ""
        priors.warnings.append(
            f"{len(setup.outliers)} GNSS fixes disagree with the odometry (multipath or jumps) and are not used, "
            f"at {listed}{more} s after the first fix (summary.json gnss.outliers)"
        )
    # GNC weighs Gaussian factors only (the screened fixes are known inliers there).
    kernel = "none" if config.graph.robust_kernel == "gnc" else config.gnss.robust_kernel
    priors.positions = setup.position_priors(kernel, config.gnss.robust_kernel_width)
    priors.setup = setup
    # config.yaml records the frame: the origin a default took is written back.
    if config.gnss.origin is None:
        frame = setup.frame
        config.gnss.origin = (frame.latitude, frame.longitude, frame.height)
    return priors


def gnss_summary(priors: GraphPriors, map_to_enu: np.ndarray | None, map_points: np.ndarray) -> dict:
    """summary.json's ``gnss`` and ``georeference`` entries ({} without GNSS)."""
    if priors.setup is None:
        return {"gnss": {"used": False, "warning": priors.warning}} if priors.warning else {}
    from slam.gnss import georeference

    setup = priors.setup
    geo = georeference(setup, map_to_enu, map_points)
    fixes = setup.fixes
    return {
        "gnss": {
            "used": True,
            "topic": fixes.topic,
            "messages": len(fixes),
            "unreadable": fixes.unreadable,
            "priors": len(setup.priors),
            "dropped": setup.dropped,
            "outliers": setup.outliers,
            **geo["frame"],
        },
        "georeference": geo["georeference"],
    }


def write_geojson(path: Path, priors: GraphPriors, map_to_enu: np.ndarray, stamps_ns, poses) -> None:
    """trajectory.geojson (with GNSS only)."""
    from slam.gnss import trajectory_geojson

    data = trajectory_geojson(priors.setup.frame, map_to_enu, np.asarray(stamps_ns), poses, priors.setup.outliers)
    path.write_text(json.dumps(data) + "\n")
