"""`map merge`: two mapping sessions into one map database, in the first session's frame.

1. The second session is a map database, or a bag that is built first (``map build`` with
   the first map's config, into a temporary folder).
2. Inter-session loops: the second session's keyframes, in order, go through the
   relocalization state machine against the first map (``slam.relocalization.MapLocalizer``
   with the stored descriptors, checking every keyframe once locked): every accepted ICP
   match is a loop between the two sessions.
3. One pose graph over both sessions: each session's optimized keyframe chain as between
   factors (its own loops are already in it), the inter-session loops as factors weighed by
   graduated non-convexity (truncated least squares), so a wrong loop is switched off
   instead of bending the map; the first session's first keyframe is held fixed.
4. One database: both sessions' keyframes with the new poses, places, descriptors of the
   recognizers both sessions hold (same parameters), all loops.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from slam.errors import InputError


def _is_database(path: Path) -> bool:
    from slam.database import check_integrity

    if not path.is_file():
        return False
    if path.suffix == ".db":
        return True
    try:
        check_integrity(path)
    except InputError:
        return False
    return True


def inter_session_loops(first, second, config, recognizer: str | None = None) -> list:
    """``slam.loops.LoopEdge`` s from second-session keyframes (``query_id`` = its row) to
    first-session keyframes (``match_id``), each accepted by ICP in the relocalization
    state machine."""
    from slam.loops import LoopEdge
    from slam.relocalization import MapLocalizer
    from slam.types import Place

    name = recognizer or config.relocalization.recognizer or first.default_recognizer
    if name not in second.recognizers:
        raise InputError(f"the second session holds no '{name}' descriptors (it has: {', '.join(sorted(second.recognizers))})")
    if first.recognizers.get(name) is not None and first.recognizers[name].state != second.recognizers[name].state:
        raise InputError(f"the two sessions' '{name}' recognizers have different parameters: descriptors do not compare")
    # Check every keyframe once locked: each accepted check is one more inter-session loop.
    reloc = config.relocalization.model_copy(update={"reverify_distance": 0.0})
    localizer = MapLocalizer(first, reloc, config.loops.verification, name)
    descriptors = second.recognizers[name].descriptors
    for row in range(len(second)):
        place = Place(keyframe_id=row, stamp_ns=int(second.stamps_ns[row]), points=second.place(row))
        localizer.add_place(row, second.poses[row], float(second.travel[row]), place, descriptors[row])
    edges = []
    for row, match in localizer.accepted:
        edges.append(LoopEdge(
            query_id=row, match_id=match.row, query_stamp_ns=int(second.stamps_ns[row]),
            match_stamp_ns=int(first.stamps_ns[match.row]), distance=match.descriptor_distance or 0.0,
            yaw=None, accepted=True, reason="inter-session", fitness=match.fitness, rmse=match.rmse,
            transform=match.transform, information=match.information,
        ))
    return edges


def _chain_noise(gtsam, relative: np.ndarray, config):
    """Between-factor noise of consecutive keyframes of one session, growing with their
    distance like the mapping graph's odometry factors."""
    from slam.geometry import rotation_angle

    distance = float(np.linalg.norm(relative[:3, 3]))
    floor = config.odometry_sigma_floor
    sigma_t = max(config.odometry_sigma_translation * distance, floor)
    sigma_r = max(np.radians(config.odometry_sigma_rotation_deg) * max(distance, 5.0 * rotation_angle(relative)), floor)
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_r] * 3 + [sigma_t] * 3))


def optimize_sessions(first, second, loops: list, config) -> tuple[np.ndarray, list[float]]:
    """Poses of both sessions' keyframes (first rows, then second) in the first map's frame,
    and the GNC weight of every inter-session loop (near 0: rejected)."""
    import gtsam

    from slam.graph import loop_covariance
    from slam.loops import LoopEdge

    offset = len(first)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    # The second session's initial frame from its first loop (the relocalization lock).
    edge = loops[0]
    first_from_second = first.poses[edge.match_id] @ edge.transform @ np.linalg.inv(second.poses[edge.query_id])
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(first.poses[0]), gtsam.noiseModel.Diagonal.Sigmas(np.full(6, 1e-6))))
    known = 1
    for base, database, initial in ((0, first, np.eye(4)), (offset, second, first_from_second)):
        for row in range(len(database)):
            values.insert(base + row, gtsam.Pose3(initial @ database.poses[row]))
            if row == 0 or database.sessions[row] != database.sessions[row - 1]:
                continue
            relative = np.linalg.inv(database.poses[row - 1]) @ database.poses[row]
            graph.add(gtsam.BetweenFactorPose3(
                base + row - 1, base + row, gtsam.Pose3(relative), _chain_noise(gtsam, relative, config.graph)
            ))
            known += 1
    if second.sessions.max() > 0 or first.sessions.max() > 0:
        # A merged database's later sessions have no chain to their earlier one: anchor each
        # on its own loops (kept in the database) with the original measurements.
        for base, database in ((0, first), (offset, second)):
            for (match, query), transform, information, rmse in zip(
                database.loops, database.loop_transforms, database.loop_information, database.loop_rmse
            ):
                if database.sessions[match] == database.sessions[query]:
                    continue
                stored = LoopEdge(int(query), int(match), 0, 0, 0.0, None, True, "", 1.0, float(rmse), transform, information)
                noise = gtsam.noiseModel.Gaussian.Covariance(loop_covariance(stored, config.loops.verification))
                graph.add(gtsam.BetweenFactorPose3(base + int(match), base + int(query), gtsam.Pose3(transform), noise))
                known += 1
    for edge in loops:
        noise = gtsam.noiseModel.Gaussian.Covariance(loop_covariance(edge, config.loops.verification))
        graph.add(gtsam.BetweenFactorPose3(edge.match_id, offset + edge.query_id, gtsam.Pose3(edge.transform), noise))
    params = gtsam.GncLMParams(gtsam.LevenbergMarquardtParams())
    params.setLossType(gtsam.GncLossType.TLS)
    params.setKnownInliers(list(range(known)))
    optimizer = gtsam.GncLMOptimizer(graph, values, params)
    result = optimizer.optimize()
    weights = [float(w) for w in np.asarray(optimizer.getWeights())[known:]]
    poses = np.stack([result.atPose3(i).matrix() for i in range(offset + len(second))])
    return poses, weights


def merge_databases(first, second, poses: np.ndarray, loops: list, weights: list[float]):
    """One database holding both sessions (the second's rows after the first's)."""
    from slam.database import MapDatabase, RecognizerData

    offset = len(first)
    quantum = max(first.place_quantum, second.place_quantum)
    points = np.concatenate([
        np.round(first.place_points.astype(np.float64) * (first.place_quantum / quantum)),
        np.round(second.place_points.astype(np.float64) * (second.place_quantum / quantum)),
    ]).astype(np.int16)  # both requantized to the coarser of the two steps
    offsets = np.concatenate([first.place_offsets, second.place_offsets[1:] + first.place_offsets[-1]])
    intensity = None
    if first.place_intensity is not None and second.place_intensity is not None:
        intensity = np.concatenate([first.place_intensity, second.place_intensity])
    recognizers = {
        name: RecognizerData(name, entry.state, np.concatenate([entry.descriptors, second.recognizers[name].descriptors]))
        for name, entry in first.recognizers.items()
        if name in second.recognizers and second.recognizers[name].state == entry.state
    }
    kept = [edge for edge, weight in zip(loops, weights) if weight > 0.5]
    inter = np.array([[e.match_id, offset + e.query_id] for e in kept], dtype=np.int64).reshape(-1, 2)
    return MapDatabase(
        stamps_ns=np.concatenate([first.stamps_ns, second.stamps_ns]),
        poses=poses,
        odometry_poses=np.concatenate([first.odometry_poses, second.odometry_poses]),
        travel=np.concatenate([first.travel, second.travel]),
        sessions=np.concatenate([first.sessions, second.sessions + int(first.sessions.max()) + 1]).astype(np.int32),
        scan_indices=np.concatenate([first.scan_indices, second.scan_indices]),
        place_points=points, place_offsets=offsets, place_quantum=quantum,
        place_voxel_size=max(first.place_voxel_size, second.place_voxel_size), place_intensity=intensity,
        recognizers=recognizers, default_recognizer=first.default_recognizer, config=first.config,
        session_info=first.session_info + second.session_info,
        loops=np.concatenate([first.loops, second.loops + offset, inter]),
        loop_transforms=np.concatenate([first.loop_transforms, second.loop_transforms,
                                        np.array([e.transform for e in kept]).reshape(-1, 4, 4)]),
        loop_information=np.concatenate([first.loop_information, second.loop_information,
                                         np.array([e.information for e in kept]).reshape(-1, 6, 6)]),
        loop_rmse=np.concatenate([first.loop_rmse, second.loop_rmse, np.array([e.rmse for e in kept])]),
    )


def run_merge(
    first_path: Path,
    second_path: Path,
    out: Path,
    config=None,
    recognizer: str | None = None,
    topic: str | None = None,
    force: bool = False,
    progress: bool = True,
) -> dict:
    """Merge ``second_path`` (database or bag) into ``first_path``'s map; writes ``out``."""
    from slam.database import open_database, write_database

    out = Path(out)
    if out.exists() and (out.is_dir() or not force):
        raise InputError(f"{out} exists: pass --force to replace it" if out.is_file() else f"{out} is a folder")
    from slam.config import with_section

    first = open_database(first_path)
    if config is None:
        # The first map's config for building a second bag like it, with today's
        # relocalization defaults for finding the inter-session loops.
        config = with_section(first.loop_config(), "relocalization", {})
    second_path = Path(second_path)
    if _is_database(second_path):
        second = open_database(second_path)
    else:
        from pipelines.build import BuildPipeline

        if topic:
            config = config.model_copy(update={"input": config.input.model_copy(update={"topic": topic})})
        with tempfile.TemporaryDirectory(prefix="loopmap-merge-") as scratch:
            build_dir = Path(scratch) / "second"
            BuildPipeline(second_path, config, build_dir, progress=progress, report=False).run()
            second = open_database(build_dir / "map.db")
    loops = inter_session_loops(first, second, config, recognizer)
    if not loops:
        raise InputError(
            f"no place of {second_path} was recognized in {first_path}: the sessions do not overlap, nothing merged"
        )
    poses, weights = optimize_sessions(first, second, loops, config)
    merged = merge_databases(first, second, poses, loops, weights)
    digest = write_database(out, merged)
    return {
        "output": str(out.absolute()),
        "sha256": digest,
        "keyframes": len(merged),
        "first_keyframes": len(first),
        "second_keyframes": len(second),
        "inter_session_loops": len(loops),
        "inter_session_inliers": int(sum(w > 0.5 for w in weights)),
        "sessions": len(merged.session_info),
    }
