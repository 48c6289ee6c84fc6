"""`map merge`: any number of mapping sessions into one map.

1. **Sessions** are map databases (``map build``'s map.db, or an earlier merge's), or bags,
   built first with the first map's config.
2. **Candidates**: for every pair of sessions, each keyframe of the later one retrieves the
   earlier one's keyframes by their stored descriptors, as within a session: faiss over the
   stored retrieval keys (``loops.top_k``), re-ranked by the recognizer's own distance, kept
   under ``loops.max_descriptor_distance``, the best ``verification.candidates`` verified.
3. **Verification** is ``slam.loops.LoopDetector.verify``: the same ICP and gates as a loop
   within a session. A candidate across sessions has no odometry between its two places: its
   prior is the descriptor's yaw at the match place, and the odometry-agreement gate then
   allows what the separation gate allows (``max_separation``), the farthest apart the two
   places of any loop may be. A candidate on a place its session's build made on unreliable
   odometry (map.db's ``unsound_places``) is not verified, as within that session
   (``slam.health.reject_unsound_loops``). Jobs of candidates are independent: ``map batch``
   runs them as Ray tasks, ``map merge`` one after another (``verify_locally``).
4. **Consensus** takes over the odometry agreement: two verified loops of one session pair
   agree when the session-to-session transform of one, carried along both sessions' keyframe
   chains to the other, lands the other's query within ``max_odometry_disagreement +
   drift_fraction x travel`` and ``max_rotation_disagreement_deg``, the within-session
   gate's bounds. The largest set of mutually agreeing loops joins the pair when it holds at
   least ``loops.temporal_consistency`` loops, as many agreeing queries as a loop needs within
   a session. A session no pair joins stays apart, in its own frame, and is listed with why.
5. **One pose graph** (``slam.graph.optimize_sessions``): every session's odometry chain and
   its own loops, the consistent inter-session loops, one prior per connected component (its
   first session keeps its frame), graduated non-convexity over all loop factors.
6. **The components, checked** (``join_components``, ``pipelines.place_votes``): a component
   says which places of any two of its sessions coincide, and the verification has tried many
   of them. Every two sessions of a component, joined pair or not, vote with those tries; when
   more refute the merged map than confirm it, the join is undone (the pair's own, else the
   weakest ones connecting the pair) and the graph optimized again. Consensus alone cannot
   tell a revisit from another block of the same design driven the same way: its loops agree
   on one transform too, and a chain of such pairs joined four orchards into one.
7. **Outputs**: the main component's (most sessions; ties: the earliest) map.db and map.ply
   (the places of map.db moved by their merged poses), every session's trajectory, merge.json
   and report.html. ``--out FILE.db`` writes that database only (the two-session form).
"""

from __future__ import annotations

import json
import os
import secrets
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from slam.errors import InputError
from slam.health import UNSOUND_REASON


@dataclass
class SessionInput:
    """One session as given: its map database and, when it came from a build folder, that folder."""

    name: str
    source: str
    database_path: Path
    build_dir: Path | None = None


@dataclass
class VerifyJob:
    """Keyframes ``rows`` (first, end) of session ``query`` to search for and verify in
    session ``match``. Paths only: descriptors and places are read where the job runs."""

    match: int
    query: int
    match_database: str
    query_database: str
    recognizer: str
    rows: tuple[int, int]


@dataclass
class VerifyResult:
    match: int
    query: int
    candidates: int
    verified: int
    loops: list  # slam.types.LoopEdge, accepted
    rejected: dict[str, int] = field(default_factory=dict)  # by the gate that rejected
    cpu_seconds: float = 0.0  # the job's process CPU time
    tried: list = field(default_factory=list)  # (query row, match row, gate; "" accepted), in order


@dataclass
class PairResult:
    match: int
    query: int
    candidates: int = 0
    verified: int = 0
    accepted: int = 0
    consistent: list = field(default_factory=list)  # LoopEdge, mutually agreeing
    rejected: dict[str, int] = field(default_factory=dict)
    cpu_seconds: float = 0.0
    joined: bool = False
    transform: np.ndarray | None = None  # query session frame -> match session frame
    loops: list = field(default_factory=list)  # LoopEdge, every accepted one
    tried: list = field(default_factory=list)  # VerifyResult.tried of all its jobs
    votes: object | None = None  # pipelines.place_votes.Votes in the last component holding both
    undone: str | None = None  # why a join with enough agreeing loops was undone (step 6)


Verifier = Callable[[list[VerifyJob], dict], list[VerifyResult]]


# -- inputs --------------------------------------------------------------------------------------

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


def session_name(path: Path) -> str:
    """``A/map.db`` -> ``A``; ``summer/bag`` -> ``summer``; ``x.mcap`` -> ``x``."""
    path = Path(path).absolute()
    if path.name in ("map.db", "bag"):
        return path.parent.name
    return path.stem if path.is_file() else path.name


def _unique_names(names: Sequence[str]) -> list[str]:
    seen: Counter = Counter()
    unique = []
    for name in names:
        seen[name] += 1
        unique.append(name if seen[name] == 1 else f"{name}-{seen[name]}")
    return unique


# -- candidates, verification, consensus -----------------------------------------------------------

def pair_candidates(
    match_db, query_db, recognizer: str, loops_config, rows: Sequence[int] | None = None,
) -> list[tuple[int, list]]:
    """Per query row (of ``rows``, default all), the match rows its stored descriptor
    retrieves, ranked (see step 2)."""
    from descriptors import from_state

    entry, query_entry = match_db.recognizers[recognizer], query_db.recognizers[recognizer]
    compare = entry.recognizer(from_state).compare
    index = entry.search_index()
    out = []
    for row in range(len(query_db)) if rows is None else rows:
        ranked = []
        for match, _ in index.search(query_entry.keys[row], loops_config.top_k):
            distance, yaw = compare(query_entry.descriptors[row], entry.descriptors[match])
            if distance <= loops_config.max_descriptor_distance:
                ranked.append((int(match), float(distance), None if yaw is None else float(yaw)))
        ranked.sort(key=lambda item: item[1])
        if ranked:
            out.append((row, ranked[: loops_config.verification.candidates]))
    return out


def _gate(reason: str) -> str:
    """The gate of a rejection reason, without its numbers ("fitness 0.12 < 0.30" -> "fitness")."""
    words = []
    for word in reason.split():
        if any(ch.isdigit() for ch in word):
            break
        words.append(word)
    return " ".join(words) or reason


def verify_candidates(job: VerifyJob, loops_config: dict) -> VerifyResult:
    """A job's candidates (step 2) and their ``slam.loops.LoopDetector.verify`` (step 3); per
    query row the first accepted candidate is its loop, as within a session."""
    from slam.config import LoopConfig
    from slam.database import open_database
    from slam.geometry import yaw_rotation
    from slam.loops import LoopDetector
    from slam.types import Keyframe, LoopEdge, Place

    cpu_start = time.process_time()
    config = LoopConfig(**loops_config)
    ver = config.verification
    cross = config.model_copy(update={"verification": ver.model_copy(update={
        "max_odometry_disagreement": ver.max_separation, "drift_fraction": 0.0,
    })})
    detector = LoopDetector(cross, recognizer=None)
    match_db, query_db = open_database(job.match_database), open_database(job.query_database)
    offset = len(match_db)  # the detector caches prepared clouds by keyframe id: one id space

    def keyframe(database, row: int, key: int, pose: np.ndarray) -> Keyframe:
        stamp = int(database.stamps_ns[row])
        return Keyframe(key, int(database.scan_indices[row]), stamp, pose, 0.0,
                        Place(keyframe_id=key, stamp_ns=stamp, points=database.place(row)))

    candidates = pair_candidates(match_db, query_db, job.recognizer, config, range(*job.rows))
    result = VerifyResult(job.match, job.query, sum(len(ranked) for _, ranked in candidates), 0, [])
    rejected: Counter = Counter()
    for query_row, ranked in candidates:
        for match_row, distance, yaw in ranked:
            if query_db.unsound(query_row) or match_db.unsound(match_row):
                # The sessions' own gate (slam.health.reject_unsound_loops): a place laid out by
                # odometry in error is smeared, and no check can tell a loop on it from that error.
                rejected[UNSOUND_REASON] += 1
                continue
            match = keyframe(match_db, match_row, match_row, match_db.poses[match_row])
            prior = match.pose @ yaw_rotation(yaw if yaw is not None else 0.0)
            query = keyframe(query_db, query_row, offset + query_row, prior)
            # yaw None: the prior is already the descriptor's yaw, no second start from it.
            edge = LoopEdge(query_id=query_row, match_id=match_row, query_stamp_ns=query.stamp_ns,
                            match_stamp_ns=match.stamp_ns, distance=distance, yaw=None)
            detector.verify(edge, query, match)
            edge.yaw = yaw
            result.verified += 1
            if edge.accepted:
                edge.reason = "inter-session"
                result.loops.append(edge)
                result.tried.append((query_row, match_row, ""))
                break
            rejected[_gate(edge.reason)] += 1
            result.tried.append((query_row, match_row, _gate(edge.reason)))
    result.rejected = dict(rejected)
    result.cpu_seconds = time.process_time() - cpu_start
    return result


def verify_locally(jobs: list[VerifyJob], loops_config: dict) -> list[VerifyResult]:
    return [verify_candidates(job, loops_config) for job in jobs]


def _session_transform(match_db, query_db, edge) -> np.ndarray:
    """The query session's frame -> the match session's frame, by one loop."""
    return match_db.poses[edge.match_id] @ edge.transform @ np.linalg.inv(query_db.poses[edge.query_id])


def _drift_scale(database, a: int, b: int) -> float:
    """Metres over which odometry drifts between two keyframes of one database: the travel
    between them in one session, the straight distance across an earlier merge's sessions."""
    if database.sessions[a] == database.sessions[b]:
        return abs(float(database.travel[a] - database.travel[b]))
    return float(np.linalg.norm(database.poses[a, :3, 3] - database.poses[b, :3, 3]))


def consistent_loops(match_db, query_db, loops: Sequence, verification) -> list:
    """The largest set of mutually agreeing loops of one session pair (step 4), greedily:
    loops agreeing with the most others first."""
    from slam.geometry import rotation_angle

    n = len(loops)
    transforms = [_session_transform(match_db, query_db, edge) for edge in loops]
    agree = np.eye(n, dtype=bool)
    for i in range(n):
        for j in range(i + 1, n):
            a, b = loops[i], loops[j]
            carried = transforms[i] @ query_db.poses[b.query_id]
            measured = match_db.poses[b.match_id] @ b.transform
            disagreement = np.linalg.inv(measured) @ carried
            travel = _drift_scale(match_db, a.match_id, b.match_id) + _drift_scale(query_db, a.query_id, b.query_id)
            allowed = verification.max_odometry_disagreement + verification.drift_fraction * travel
            agree[i, j] = agree[j, i] = bool(
                np.linalg.norm(disagreement[:3, 3]) <= allowed
                and np.degrees(rotation_angle(disagreement)) <= verification.max_rotation_disagreement_deg
            )
    chosen: list[int] = []
    for i in np.argsort(-agree.sum(axis=1), kind="stable"):
        if all(agree[i, j] for j in chosen):
            chosen.append(int(i))
    return [loops[i] for i in chosen]


def find_inter_session_loops(
    databases: Sequence, recognizer: str, loops_config, paths: Sequence[Path],
    verify: Verifier | None = None, chunk_queries: int = 32,
) -> list[PairResult]:
    """Steps 2-4 for every pair of sessions (the later one queries the earlier one)."""
    pairs: dict[tuple[int, int], PairResult] = {}
    jobs = []
    for q in range(len(databases)):
        for m in range(q):
            pair = pairs[(m, q)] = PairResult(m, q)
            if not _comparable(databases[m], databases[q], recognizer):
                pair.rejected = {"different recognizer parameters": 1}
                continue
            for start in range(0, len(databases[q]), chunk_queries):
                rows = (start, min(start + chunk_queries, len(databases[q])))
                jobs.append(VerifyJob(m, q, str(paths[m]), str(paths[q]), recognizer, rows))
    for result in (verify or verify_locally)(jobs, loops_config.model_dump(mode="json")):
        pair = pairs[(result.match, result.query)]
        pair.candidates += result.candidates
        pair.verified += result.verified
        pair.cpu_seconds += result.cpu_seconds
        pair.consistent.extend(result.loops)
        pair.tried.extend(result.tried)
        for gate, count in result.rejected.items():
            pair.rejected[gate] = pair.rejected.get(gate, 0) + count
    for (m, q), pair in pairs.items():
        pair.accepted = len(pair.consistent)
        pair.consistent.sort(key=lambda edge: edge.query_id)
        pair.loops = list(pair.consistent)
        pair.consistent = consistent_loops(databases[m], databases[q], pair.consistent, loops_config.verification)
        pair.joined = len(pair.consistent) >= loops_config.temporal_consistency
        if pair.joined:
            pair.transform = _session_transform(databases[m], databases[q], pair.consistent[0])
    return list(pairs.values())


def _comparable(first, second, recognizer: str) -> bool:
    return (
        recognizer in first.recognizers and recognizer in second.recognizers
        and first.recognizers[recognizer].state == second.recognizers[recognizer].state
    )


def _pair_reason(pair: PairResult, minimum: int) -> str:
    if "different recognizer parameters" in pair.rejected:
        return "different recognizer parameters"
    if not pair.candidates:
        return "no place within the descriptor distance"
    if pair.undone:
        return pair.undone
    if not pair.accepted:
        gates = ", ".join(f"{gate} ({count})" for gate, count in sorted(pair.rejected.items(), key=lambda kv: -kv[1]))
        return f"{pair.verified} candidates verified, none passed ICP's gates: {gates}"
    return f"{pair.accepted} verified loops, at most {len(pair.consistent)} agree (< {minimum})"


# -- the joint graph -------------------------------------------------------------------------------

def _frames(count: int, pairs: Sequence[PairResult]) -> tuple[list[list[int]], list[np.ndarray]]:
    """Components of the joined pairs and each session's frame -> its component's first
    session's frame (through a spanning tree of the joined pairs)."""
    from slam.graph import session_components

    joined = [p for p in pairs if p.joined]
    components = session_components(count, [(p.match, p.query) for p in joined])
    frames = [np.eye(4) for _ in range(count)]
    for component in components:
        reached, frontier = {component[0]}, [component[0]]
        while frontier:
            a = frontier.pop()
            for p in joined:
                if p.match == a and p.query not in reached:
                    b, frames[p.query] = p.query, frames[a] @ p.transform
                elif p.query == a and p.match not in reached:
                    b, frames[p.match] = p.match, frames[a] @ np.linalg.inv(p.transform)
                else:
                    continue
                reached.add(b)
                frontier.append(b)
    return components, frames


def optimize_merged(databases: Sequence, pairs: Sequence[PairResult], frames: Sequence[np.ndarray], config):
    """Poses of every session's keyframes after one optimization (step 5), and the graph
    weight of each pair's consistent loops, by (match, query)."""
    from slam.graph import SessionChain, SessionLoop, optimize_sessions
    from slam.types import LoopEdge

    chains, where = [], []  # where[u][row] = (chain, row in chain)
    for u, database in enumerate(databases):
        lookup = {}
        for session in np.unique(database.sessions):
            rows = np.nonzero(database.sessions == session)[0]
            for position, row in enumerate(rows):
                lookup[int(row)] = (len(chains), position)
            chains.append(SessionChain(database.odometry_poses[rows], frames[u] @ database.poses[rows]))
        where.append(lookup)
    loops = []
    for u, database in enumerate(databases):
        for (match, query), transform, information, rmse in zip(
            database.loops, database.loop_transforms, database.loop_information, database.loop_rmse
        ):
            (mc, mr), (qc, qr) = where[u][int(match)], where[u][int(query)]
            edge = LoopEdge(qr, mr, 0, 0, 0.0, None, True, "stored", 1.0, float(rmse), transform, information)
            loops.append(SessionLoop(mc, qc, edge))
    inter_start = len(loops)
    inter_keys = []
    for pair in pairs:
        if not pair.joined:
            continue
        for edge in pair.consistent:
            (mc, mr), (qc, qr) = where[pair.match][edge.match_id], where[pair.query][edge.query_id]
            local = LoopEdge(qr, mr, edge.query_stamp_ns, edge.match_stamp_ns, edge.distance, edge.yaw, True,
                             edge.reason, edge.fitness, edge.rmse, edge.transform, edge.information)
            loops.append(SessionLoop(mc, qc, local))
            inter_keys.append((pair.match, pair.query))
    result = optimize_sessions(chains, loops, config.graph, config.loops.verification)
    poses = []
    for u, database in enumerate(databases):
        poses.append(np.stack([result.poses[c][r] for c, r in (where[u][row] for row in range(len(database)))]))
    weights: dict[tuple[int, int], list[float]] = {}
    inter_weights = result.loop_weights[inter_start:] if result.loop_weights else [1.0] * len(inter_keys)
    for key, weight in zip(inter_keys, inter_weights):
        weights.setdefault(key, []).append(float(weight))
    return poses, weights, result


def join_components(databases: Sequence, pairs: Sequence[PairResult], config, names: Sequence[str]):
    """Steps 5 and 6: the pose graph of the joined pairs, then every two sessions of one
    component voted on by the places of theirs the merged poses put together
    (``pipelines.place_votes``). While some pair is contradicted, a join it contradicts is
    undone and the graph optimized again: first the contradicted pairs' own joins, else the
    weakest joins connecting the most contradicted pair. Every round undoes a join, so it
    ends. Returns (components, poses, graph weights by pair, graph result, optimizations)."""
    from pipelines.place_votes import place_votes, weakest_cut

    separation = config.loops.verification.max_separation
    optimizations = 0
    while True:
        optimizations += 1
        components, frames = _frames(len(databases), pairs)
        poses, weights, graph = optimize_merged(databases, pairs, frames, config)
        component_of = {u: k for k, component in enumerate(components) for u in component}
        contradicted = []
        for p in pairs:
            if component_of[p.match] == component_of[p.query]:
                loops = {(edge.query_id, edge.match_id): edge for edge in p.loops}
                p.votes = place_votes(poses[p.match], poses[p.query], p.tried, loops, separation)
                contradicted += [p] if p.votes.contradicted else []
        if not contradicted:
            return components, poses, weights, graph, optimizations
        own = [p for p in contradicted if p.joined]
        for p in own:
            p.joined = False
            p.undone = (f"{len(p.consistent)} agreeing loops, contradicted by the places they put together: "
                        f"of {p.votes.confirmed + p.votes.refuted} tried, {p.votes.describe()}")
        if own:
            continue
        worst = max(contradicted, key=lambda p: p.votes.refuted - p.votes.confirmed)
        links = [p for p in pairs if p.joined]
        cut = weakest_cut(len(databases), [(p.match, p.query) for p in links], [p.votes.confirmed for p in links],
                          worst.match, worst.query)
        for i in cut:
            links[i].joined = False
            links[i].undone = (
                f"{len(links[i].consistent)} agreeing loops, undone: they made {names[worst.match]} and "
                f"{names[worst.query]} one place, where of {worst.votes.confirmed + worst.votes.refuted} places "
                f"of theirs tried, {worst.votes.describe()}"
            )


def merge_databases(databases: Sequence, poses: Sequence[np.ndarray], inter: Sequence[tuple[int, int, object]]):
    """One database of ``databases`` in order (rows concatenated, sessions renumbered), with
    ``poses`` and the inter-session loops ``inter`` = (match database, query database, LoopEdge)."""
    from slam.database import MapDatabase, RecognizerData

    offsets = np.concatenate([[0], np.cumsum([len(d) for d in databases])]).astype(np.int64)
    quantum = max(d.place_quantum for d in databases)
    # Requantized to the coarsest of the steps.
    points = np.concatenate([
        np.round(d.place_points.astype(np.float64) * (d.place_quantum / quantum)) for d in databases
    ]).astype(np.int16)
    place_offsets = [databases[0].place_offsets]
    for d in databases[1:]:
        place_offsets.append(d.place_offsets[1:] + place_offsets[-1][-1])
    intensity = None
    if all(d.place_intensity is not None for d in databases):
        intensity = np.concatenate([d.place_intensity for d in databases])
    unsound = None
    if any(d.unsound_places is not None for d in databases):
        unsound = np.concatenate([np.zeros(len(d), bool) if d.unsound_places is None else d.unsound_places
                                  for d in databases])
    first = databases[0]
    recognizers = {}
    for name, entry in first.recognizers.items():
        if all(name in d.recognizers and d.recognizers[name].state == entry.state for d in databases):
            recognizers[name] = RecognizerData(
                name, entry.state, np.concatenate([d.recognizers[name].descriptors for d in databases]),
                np.concatenate([d.recognizers[name].keys for d in databases]),
            )
    session_base = np.concatenate([[0], np.cumsum([int(d.sessions.max()) + 1 for d in databases])])
    inter_pairs = np.array([[offsets[m] + e.match_id, offsets[q] + e.query_id] for m, q, e in inter],
                           dtype=np.int64).reshape(-1, 2)
    return MapDatabase(
        stamps_ns=np.concatenate([d.stamps_ns for d in databases]),
        poses=np.concatenate(poses),
        odometry_poses=np.concatenate([d.odometry_poses for d in databases]),
        travel=np.concatenate([d.travel for d in databases]),
        sessions=np.concatenate([d.sessions + session_base[i] for i, d in enumerate(databases)]).astype(np.int32),
        scan_indices=np.concatenate([d.scan_indices for d in databases]),
        place_points=points, place_offsets=np.concatenate(place_offsets), place_quantum=quantum,
        place_voxel_size=max(d.place_voxel_size for d in databases), place_intensity=intensity,
        recognizers=recognizers, default_recognizer=first.default_recognizer, config=first.config,
        session_info=[info for d in databases for info in d.session_info],
        loops=np.concatenate([*(d.loops + offsets[i] for i, d in enumerate(databases)), inter_pairs]),
        loop_transforms=np.concatenate([*(d.loop_transforms for d in databases),
                                        np.array([e.transform for _, _, e in inter]).reshape(-1, 4, 4)]),
        loop_information=np.concatenate([*(d.loop_information for d in databases),
                                         np.array([e.information for _, _, e in inter]).reshape(-1, 6, 6)]),
        loop_rmse=np.concatenate([*(d.loop_rmse for d in databases), np.array([e.rmse for _, _, e in inter])]),
        unsound_places=unsound,
    )


def places_map(database, voxel_size: float, chunk_points: int = 500_000) -> tuple[np.ndarray, np.ndarray | None]:
    """Every keyframe's place moved by its pose, one point per ``voxel_size`` voxel (merged a
    chunk at a time, as ``slam.mapping.assemble_map`` merges segments)."""
    from slam.geometry import transform_points, voxel_downsample

    has_intensity = database.place_intensity is not None
    points, intensity = np.empty((0, 3)), (np.empty(0, np.float32) if has_intensity else None)
    pending, pending_intensity, size = [], [], 0
    for row in range(len(database)):
        start, end = database.place_offsets[row], database.place_offsets[row + 1]
        pending.append(transform_points(database.poses[row], database.place(row)))
        if has_intensity:
            pending_intensity.append(database.place_intensity[start:end].astype(np.float32))
        size += end - start
        if size >= chunk_points or row == len(database) - 1:
            points = np.concatenate([points, *pending])
            if has_intensity:
                intensity = np.concatenate([intensity, *pending_intensity])
            points, intensity = voxel_downsample(points, voxel_size, intensity)
            pending, pending_intensity, size = [], [], 0
    return points, intensity


def _write_trajectory(path: Path, session: SessionInput, database, poses: np.ndarray) -> str:
    """The session's scan trajectory moved like its keyframes when its build's odometry.tum
    is beside its map.db (one session), else its keyframes. Returns what was written."""
    from slam.mapping import correct_scan_poses
    from slam.trajectory import read_tum, write_tum

    odometry = session.build_dir / "odometry.tum" if session.build_dir is not None else None
    if odometry is not None and odometry.is_file() and int(database.sessions.max()) == 0:
        stamps, scan_odometry = read_tum(odometry)
        moved = correct_scan_poses(stamps, scan_odometry, database.stamps_ns, database.odometry_poses, poses)
        write_tum(path, stamps, moved)
        return "scans"
    write_tum(path, database.stamps_ns, poses)
    return "keyframes"


# -- the command ---------------------------------------------------------------------------------

def resolve_sessions(
    inputs: Sequence[Path], scratch: Path, config, topic: str | None, progress: bool,
) -> tuple[list[SessionInput], object]:
    """Each input as a map database: bags are built (``map build``) into ``scratch``. Returns
    the sessions and the config (the first database's, unless one was given)."""
    from slam.config import with_section
    from slam.database import open_database

    paths = [Path(p) for p in inputs]
    for path in paths:
        if not path.exists():
            raise InputError(f"{path} does not exist")
    names = _unique_names([session_name(p) for p in paths])
    if config is None:
        first_db = next((p for p in paths if _is_database(p)), None)
        if first_db is None:
            from slam.config import load_config

            config = load_config("default", {})
        else:
            # The first map's config for building bags like it, with today's relocalization defaults.
            config = with_section(open_database(first_db).loop_config(), "relocalization", {})
    if topic:
        config = config.model_copy(update={"input": config.input.model_copy(update={"topic": topic})})
    sessions = []
    for name, path in zip(names, paths):
        if _is_database(path):
            sessions.append(SessionInput(name, str(path), path, path.parent))
            continue
        from pipelines.build import BuildPipeline

        build_dir = scratch / name
        BuildPipeline(path, config, build_dir, progress=progress, report=False).run()
        sessions.append(SessionInput(name, str(path), build_dir / "map.db", build_dir))
    return sessions, config


def run_merge(
    inputs: Sequence[Path],
    out: Path,
    config=None,
    recognizer: str | None = None,
    topic: str | None = None,
    force: bool = False,
    progress: bool = True,
    verify: Verifier | None = None,
) -> dict:
    """Merge the sessions ``inputs`` (map databases or bags) into ``out`` (a folder, or a
    ``.db`` file for the merged database alone); returns the merge.json summary."""
    if len(inputs) < 2:
        raise InputError("map merge needs two sessions or more")
    out = Path(out)
    database_only = out.suffix == ".db"
    if database_only and out.exists() and (out.is_dir() or not force):
        raise InputError(f"{out} exists: pass --force to replace it" if out.is_file() else f"{out} is a folder")
    if not database_only:
        from pipelines.output import check_output_dir

        check_output_dir(out, force)
    from slam.leftovers import removed_when_done

    # The bags' builds: removed when the merge ends, however it ends.
    scratch = Path(tempfile.gettempdir()) / f"loopmap-merge-{os.getpid()}-{secrets.token_hex(4)}"
    with removed_when_done([scratch]):
        scratch.mkdir(mode=0o700)
        sessions, config = resolve_sessions(inputs, scratch, config, topic, progress)
        return merge_sessions(sessions, out, config, recognizer, force, verify, database_only)


def merge_sessions(
    sessions: Sequence[SessionInput], out: Path, config, recognizer: str | None = None,
    force: bool = False, verify: Verifier | None = None, database_only: bool = False,
    batch: dict | None = None,
) -> dict:
    """Steps 2-7 on sessions that are map databases already (``map batch`` calls this, with
    ``batch``: its bags, failures included, for merge.json and the report)."""
    from slam.database import open_database, write_database

    seconds: dict[str, float] = {}
    start = time.perf_counter()
    databases = [open_database(s.database_path) for s in sessions]
    name = recognizer or config.relocalization.recognizer or databases[0].default_recognizer
    if name not in databases[0].recognizers:
        raise InputError(
            f"{sessions[0].source} holds no '{name}' descriptors (it has: {', '.join(sorted(databases[0].recognizers))})"
        )
    seconds["open"] = time.perf_counter() - start
    start = time.perf_counter()
    pairs = find_inter_session_loops(databases, name, config.loops, [s.database_path for s in sessions], verify)
    seconds["loops"] = time.perf_counter() - start
    start = time.perf_counter()
    components, poses, weights, graph, optimizations = join_components(
        databases, pairs, config, [s.name for s in sessions])
    seconds["optimization"] = time.perf_counter() - start
    main = max(components, key=len)  # the earliest of the largest: max keeps the first
    inter = [
        (p.match, p.query, edge) for p in pairs if p.joined and p.match in main
        for edge, weight in zip(p.consistent, weights.get((p.match, p.query), []))
        if weight > 0.5
    ]
    position = {u: i for i, u in enumerate(main)}
    merged = merge_databases(
        [databases[u] for u in main], [poses[u] for u in main],
        [(position[m], position[q], edge) for m, q, edge in inter],
    )
    summary = _summary(sessions, databases, pairs, components, main, weights, graph, config)
    summary["graph"]["optimizations"] = optimizations
    if batch is not None:
        summary["batch"] = batch
    if database_only:
        if len(main) < 2:
            first = pairs[0]  # the two-session form: (0, 1)
            raise InputError(
                f"{sessions[1].source} did not join {sessions[0].source} "
                f"({_pair_reason(first, config.loops.temporal_consistency)}): nothing merged"
            )
        summary["sha256"] = write_database(out, merged)
        summary["output"] = str(out.absolute())
        return summary
    from pipelines.output import staged_output_dir

    start = time.perf_counter()
    with staged_output_dir(out, force) as staging:
        summary["sha256"] = write_database(staging / "map.db", merged)
        from slam.mapping import write_ply

        voxel = max(float(config.mapping.voxel_size), float(merged.place_voxel_size))
        points, intensity = places_map(merged, voxel)
        write_ply(staging / "map.ply", points, intensity)
        summary["map_points"] = int(len(points))
        (staging / "trajectories").mkdir()
        for u, (session, database) in enumerate(zip(sessions, databases)):
            entry = summary["sessions"][u]
            entry["trajectory"] = f"trajectories/{session.name}.tum"
            entry["trajectory_of"] = _write_trajectory(staging / entry["trajectory"], session, database, poses[u])
        seconds["writing"] = time.perf_counter() - start
        summary["seconds"] = {k: round(v, 3) for k, v in seconds.items()}
        summary["output"] = str(Path(out).absolute())
        (staging / "merge.json").write_text(json.dumps(summary, indent=2) + "\n")
        write_merge_report(staging / "report.html", summary)
    return summary


def _summary(sessions, databases, pairs, components, main, weights, graph, config) -> dict:
    minimum = config.loops.temporal_consistency
    component_of = {u: k for k, component in enumerate(components) for u in component}
    entries = []
    for u, (session, database) in enumerate(zip(sessions, databases)):
        component = components[component_of[u]]
        entry = {
            "name": session.name, "input": session.source, "database": str(session.database_path),
            "keyframes": len(database), "component": component_of[u], "in_merged_map": u in main,
            "frame": sessions[component[0]].name,
        }
        if len(component) == 1:
            own = [p for p in pairs if u in (p.match, p.query)]
            best = max(own, key=lambda p: (len(p.consistent), p.accepted, p.candidates), default=None)
            entry["apart"] = True
            if best is None:
                entry["reason"] = "no other session"
            else:
                other = sessions[best.match if best.query == u else best.query].name
                entry["reason"] = f"best pair, with {other}: {_pair_reason(best, minimum)}"
        else:
            entry["apart"] = False
            if u not in main:  # a component of its own: why it did not join the merged map's
                own = [p for p in pairs if (p.match in main) != (p.query in main) and u in (p.match, p.query)]
                best = max(own, key=lambda p: (len(p.consistent), p.accepted, p.candidates), default=None)
                if best is not None:
                    other = sessions[best.match if best.query == u else best.query].name
                    entry["reason"] = f"best pair with the merged map, with {other}: {_pair_reason(best, minimum)}"
        entries.append(entry)
    pair_rows = []
    for p in pairs:
        kept = weights.get((p.match, p.query), [])
        pair_rows.append({
            "sessions": [sessions[p.match].name, sessions[p.query].name],
            "candidates": p.candidates, "verified": p.verified, "accepted_by_icp": p.accepted,
            "consistent": len(p.consistent), "joined": p.joined,
            "kept_by_graph": int(sum(w > 0.5 for w in kept)) if p.joined else 0,
            "rejected": p.rejected, "reason": "joined" if p.joined else _pair_reason(p, minimum),
            "places": None if p.votes is None else {
                "confirmed": p.votes.confirmed, "refuted": p.votes.refuted, "refuted_by": p.votes.gates,
            },
            "cpu_seconds": round(p.cpu_seconds, 3),
        })
    return {
        "format": "loopmap-merge-1",
        "sessions": entries,
        "pairs": pair_rows,
        "components": [[sessions[u].name for u in component] for component in components],
        "merged_map_sessions": [sessions[u].name for u in main],
        "apart": [e["name"] for e in entries if e["apart"]],
        "keyframes": int(sum(len(databases[u]) for u in main)),
        "inter_session_loops": int(sum(len(p.consistent) for p in pairs if p.joined)),
        "inter_session_inliers": int(sum(r["kept_by_graph"] for r in pair_rows)),
        "min_loops_to_join": minimum,
        "graph": {"initial_error": graph.initial_error, "final_error": graph.final_error},
        "recognizer": databases[0].default_recognizer,
        "config_digest": config.digest(),
    }


def write_merge_report(path: Path, summary: dict) -> None:
    """report.html of a merge (``templates/merge.html.j2``): which sessions joined, by how
    many inter-session loops, which stayed apart and why."""
    from jinja2 import Environment, FileSystemLoader, select_autoescape

    environment = Environment(
        loader=FileSystemLoader(Path(__file__).parent / "templates"), autoescape=select_autoescape(["html", "j2"]),
    )
    path.write_text(environment.get_template("merge.html.j2").render(summary=summary))
