"""The multi-session pose graph (slam.graph.optimize_sessions) on synthetic chains.

`map merge` and `map batch` end to end: tests/test_batch.py, tests/test_relocalize.py.
"""

from __future__ import annotations

import numpy as np

from slam.config import GraphConfig, VerificationConfig
from slam.geometry import yaw_rotation
from slam.graph import SessionChain, SessionLoop, optimize, optimize_sessions, session_components
from slam.types import LoopEdge


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    pose = yaw_rotation(yaw)
    pose[:2, 3] = (x, y)
    return pose


def _square(drift: float) -> np.ndarray:
    """Keyframes around a 10 m square, with odometry that turns ``drift`` rad too much a corner."""
    poses, pose = [np.eye(4)], np.eye(4)
    for side in range(4):
        for _ in range(10):
            pose = pose @ _pose(1.0, 0.0, 0.0)
            poses.append(pose)
        pose = pose @ _pose(0.0, 0.0, np.pi / 2 + drift)
        poses[-1] = pose
    return np.stack(poses)


def _loop(query: int, match: int, transform: np.ndarray) -> LoopEdge:
    information = np.diag([1e3, 1e3, 1e3, 1e2, 1e2, 1e2])
    return LoopEdge(query, match, 0, 0, 0.1, None, True, "accepted", 0.9, 0.05, transform, information)


def test_one_session_is_the_single_session_graph() -> None:
    odometry = _square(0.02)
    loops = [_loop(len(odometry) - 1, 0, np.eye(4))]
    graph, verification = GraphConfig(), VerificationConfig()
    single = optimize(odometry, loops, graph, verification)
    multi = optimize_sessions([SessionChain(odometry)], [SessionLoop(0, 0, loops[0])], graph, verification)
    assert multi.components == [[0]]
    assert np.allclose(multi.poses[0], single.poses, atol=1e-6)
    assert np.allclose(multi.loop_weights, single.loop_weights)
    assert np.linalg.norm(single.poses[-1][:3, 3]) < 0.1 < np.linalg.norm(odometry[-1][:3, 3])


def test_sessions_join_only_through_loops() -> None:
    first, second, third = _square(0.0), _square(0.03), _square(0.0)
    # The second session's square starts 2 m along the first one's first side, where its
    # keyframe q is the first session's q + 2; its initial values are 0.3 m off.
    offset = _pose(2.0, 0.0, 0.0)
    loops = [SessionLoop(0, 1, _loop(q, q + 2, np.eye(4))) for q in (0, 2, 4, 6)]
    chains = [
        SessionChain(first),
        SessionChain(second, _pose(2.3, 0.0, 0.0) @ second),
        SessionChain(third, _pose(50.0, 0.0, 0.0) @ third),
    ]
    result = optimize_sessions(chains, loops, GraphConfig(), VerificationConfig())
    assert result.components == [[0, 1], [2]]
    # The first session is the anchor; the second lands where the loops put it.
    assert np.allclose(result.poses[0][0], np.eye(4), atol=1e-6)
    assert np.linalg.norm(result.poses[1][0][:3, 3] - offset[:3, 3]) < 0.05
    # The third session, reached by no loop, keeps its initial values exactly.
    assert np.allclose(result.poses[2], chains[2].initial_poses, atol=1e-9)
    assert len(result.loop_weights) == 4 and min(result.loop_weights) > 0.5


def test_components_of_sessions() -> None:
    assert session_components(5, [(3, 1), (4, 0)]) == [[0, 4], [1, 3], [2]]
    assert session_components(2, []) == [[0], [1]]


def _row(count: int) -> np.ndarray:
    """Keyframes 1 m apart along x."""
    return np.stack([_pose(float(i), 0.0, 0.0) for i in range(count)])


def test_places_vote_once_each_with_their_first_try_the_map_puts_together() -> None:
    from pipelines.place_votes import place_votes

    match, query = _row(6), _row(6)  # the merged map puts query keyframe i on match keyframe i
    here, elsewhere = _loop(0, 0, np.eye(4)), _loop(0, 0, _pose(5.0, 0.0, 0.0))
    tried = [
        (0, 0, "rmse"), (0, 1, ""),  # fails, then fits at the next candidate: one vote, against
        (1, 1, ""),  # fits where the map puts it: for
        (2, 5, "rmse"), (2, 2, ""),  # a place 3 m off is not one the map puts together: for
        (3, 3, "places"), (3, 3, "fitness"),  # ICP moved the places apart: no vote; then against
        (4, 4, ""),  # accepted, but its loop puts the query 5 m away: no vote
        (5, 5, "ambiguous: a fit"),  # a competing fit: against
    ]
    loops = {(0, 1): here, (1, 1): here, (2, 2): here, (4, 4): elsewhere}
    votes = place_votes(match, query, tried, loops, max_separation=2.8)
    assert (votes.confirmed, votes.refuted) == (2, 3) and votes.contradicted
    assert votes.gates == {"rmse": 1, "fitness": 1, "ambiguous: a fit": 1}


def test_the_weakest_joins_that_part_two_sessions_are_cut() -> None:
    from pipelines.place_votes import weakest_cut

    # Two places, each in two seasons (0-1, 2-3), joined across by two weaker pairs.
    links, weights = [(0, 1), (2, 3), (0, 2), (1, 3)], [21, 21, 8, 11]
    assert weakest_cut(4, links, weights, 0, 3) == [2, 3]
    # A chain: the one weakest link parts its ends; the weak link elsewhere stays.
    links, weights = [(0, 1), (1, 2), (2, 3), (3, 4)], [5, 9, 2, 1]
    assert weakest_cut(5, links, weights, 0, 2) == [0]
    assert weakest_cut(5, [(0, 1)], [3], 2, 3) == []  # already apart
