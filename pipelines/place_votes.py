"""Whether a merge's components are one place: the places they put together, as tried.

A component of joined sessions (``pipelines.merge``, step 5) says where every keyframe of its
sessions lies in one frame, so it says which places of any two of them coincide, joined pair
or not. The verification (step 3) has tried places of every pair: a query keyframe's
candidates, each aligned by ICP from the two places laid on each other. Where the merged map
puts a query keyframe within ``max_separation`` of a match keyframe it tried, that try tests
the map there:

* it **confirms** the map when ICP accepted it and its loop puts the query within
  ``max_separation`` of where the map does;
* it **refutes** the map when ICP laid the places on each other and the gates that judge
  how they fit there (``PLACE_GATES``: fitness, RMSE, a competing fit) rejected it;
* anything else (ICP moved the places apart, a loop elsewhere) says nothing of this spot.

One vote per query keyframe: its first try the map puts together. The verification stops at
a keyframe's first accepted candidate, so counting any of its tries would count a place that
fits by chance half the time as fitting 7 times in 8 (three candidates): the alias of a
repeated design (another block of the same rows, tree spacing and trellis) does exactly that.

A pair of sessions is **contradicted** in a component when more of its places refute the
component than confirm it: most places the map says coincide do not fit there. No constant
is tuned: the gates are the loop's, the distance the separation gate's, and the rule a
majority of the pair's own tries. ``weakest_cut`` then says which joins to undo: those with
the fewest confirming places that separate the two sessions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

# Gates judging how two places fit where ICP laid them (the others judge where it laid them).
PLACE_GATES = ("fitness", "rmse", "ambiguous")


@dataclass
class Votes:
    confirmed: int = 0
    refuted: int = 0
    gates: dict[str, int] = field(default_factory=dict)  # refuting tries, by gate

    @property
    def contradicted(self) -> bool:
        return self.refuted > self.confirmed

    def describe(self) -> str:
        gates = ", ".join(f"{gate} {count}" for gate, count in sorted(self.gates.items(), key=lambda kv: -kv[1]))
        return f"{self.refuted} fail the gates there ({gates}), {self.confirmed} pass" if self.refuted else (
            f"{self.confirmed} pass")


def place_votes(
    match_poses: np.ndarray, query_poses: np.ndarray, tried: Sequence[tuple[int, int, str]],
    loops: dict[tuple[int, int], object], max_separation: float,
) -> Votes:
    """The votes of one session pair's tries on poses of both sessions in one frame.

    ``tried``: (query row, match row, gate) of every verified candidate in the order tried,
    gate "" when ICP accepted it; ``loops``: the accepted ones' LoopEdge by (query, match)."""
    votes = Votes()
    decided: set[int] = set()
    for query, match, gate in tried:
        if query in decided:
            continue
        at = query_poses[query, :3, 3]
        if np.linalg.norm(match_poses[match, :3, 3] - at) > max_separation:
            continue  # a place the map does not put here
        if gate == "":
            decided.add(query)
            loop = loops[(query, match)]
            measured = (match_poses[match] @ loop.transform)[:3, 3]
            votes.confirmed += int(np.linalg.norm(measured - at) <= max_separation)
        elif gate.startswith(PLACE_GATES):
            decided.add(query)
            votes.refuted += 1
            votes.gates[gate] = votes.gates.get(gate, 0) + 1
    return votes


def weakest_cut(sessions: int, links: Sequence[tuple[int, int]], weights: Sequence[float], a: int, b: int) -> list[int]:
    """Indices of ``links`` (session pairs) to remove so that sessions ``a`` and ``b`` are no
    longer connected: the weakest first until they part, then every removed link whose
    return keeps them apart put back, strongest first (a minimal cut, weakest links first)."""
    from slam.graph import session_components

    def connected(removed: set[int]) -> bool:
        kept = [link for i, link in enumerate(links) if i not in removed]
        return any(a in group and b in group for group in session_components(sessions, kept))

    removed: set[int] = set()
    for i in sorted(range(len(links)), key=lambda i: (weights[i], i)):
        if not connected(removed):
            break
        removed.add(i)
    for i in sorted(removed, key=lambda i: (-weights[i], i)):
        if not connected(removed - {i}):
            removed.discard(i)
    return sorted(removed)
