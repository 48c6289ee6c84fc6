"""Sequence-based matching: a place together with its previous places.

Cylindrical Gabor context's temporal consistency (paper Sec. IV-C) joins the descriptor of
the current place with those of the ``k`` previous places and matches the longer descriptor.
Here a recognizer declares ``sequence_length`` (k) and ``sequence_stride`` (places between two
members; keyframes come every ~1 m while a place spans 10-40 m, so consecutive places are
near copies). ``describe`` stays per place; these helpers assemble the sequences from the
per-place descriptors in traversal order, so they work for any recognizer, for one session
(``slam.loops``: the database is the same list as the queries) or two (evaluation).

Members are listed in query order: ``[place t - k*s, ..., place t]``. For the database side
of an opposite-direction traversal the candidate's *following* places take their turn:
``[place j + k*s, ..., place j]`` (the query's older places were seen later by the database).

``opposite_offset`` (m places) shifts that database side by a place's length:
``[place j + m + k*s, ..., place j + m]``. A place holds the travel *before* its keyframe, so
a revisit driven the other way holds the stretch the database saw *after* keyframe j, which is
what the database place m keyframes further on holds (m = place_length / keyframe distance).
For a method whose image is centred on the cloud (cylindrical Gabor's centroid) that is the
place to compare with; the match is still reported as j, the database place at the query's
position.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from slam.types import Recognizer

FORWARD, BACKWARD = 1, -1


def sequence_settings(recognizer: Recognizer) -> tuple[int, int]:
    """(length, stride) a recognizer asks for; (0, 1) when it matches single places."""
    return int(getattr(recognizer, "sequence_length", 0)), max(1, int(getattr(recognizer, "sequence_stride", 1)))


def sequence_members(index: int, count: int, length: int, stride: int, direction: int = FORWARD,
                     opposite_offset: int = 0) -> list[int] | None:
    """Indices of the sequence ending at ``index``, in query order; ``None`` when it would
    leave ``[0, count)``. ``direction=BACKWARD`` takes the following places (database side of
    an opposite traversal), ``opposite_offset`` places further on (module docstring)."""
    start = index + (opposite_offset if direction == BACKWARD else 0)
    members = [start - direction * step * stride for step in range(length, -1, -1)]
    if min(members) < 0 or max(members) >= count:
        return None
    return members


def stack_sequence(descriptors: Sequence[np.ndarray], members: Sequence[int]) -> np.ndarray:
    """The members' descriptors stacked ``(len(members), ...)``."""
    return np.stack([np.asarray(descriptors[i]) for i in members])


def sequence_key(
    recognizer: Recognizer, descriptors: Sequence[np.ndarray], index: int, direction: int = FORWARD,
    opposite_offset: int = 0,
) -> np.ndarray | None:
    """Concatenated retrieval keys of the sequence ending at ``index`` (divided by the
    square root of its size, so distances stay on the single-place scale); ``None`` when the
    sequence leaves the list. With ``sequence_length == 0`` it is the place's own key."""
    length, stride = sequence_settings(recognizer)
    members = sequence_members(index, len(descriptors), length, stride, direction, opposite_offset)
    if members is None:
        return None
    keys = [recognizer.retrieval_key(descriptors[i]) for i in members]
    return (np.concatenate(keys) / np.sqrt(len(keys))).astype(np.float32)


def compare_sequences(
    recognizer: Recognizer,
    queries: Sequence[np.ndarray],
    query_index: int,
    database: Sequence[np.ndarray],
    candidate_index: int,
    opposite_offset: int = 0,
) -> tuple[float, float | None, int]:
    """(distance, yaw, direction) of the query's sequence against the candidate's, the better
    of the same-direction and the opposite-direction pairing. When no full sequence fits (at
    the start of a list), the places compare alone (direction ``FORWARD``).

    Members are compared pairwise with ``compare`` (so each method keeps its own distance and
    invariances) and the distances averaged; the yaw is the current pair's.
    """
    length, stride = sequence_settings(recognizer)
    query_members = sequence_members(query_index, len(queries), length, stride, FORWARD)
    if length == 0 or query_members is None:
        distance, yaw = recognizer.compare(queries[query_index], database[candidate_index])
        return distance, yaw, FORWARD
    query = stack_sequence(queries, query_members)
    best: tuple[float, float | None, int] | None = None
    for direction in (FORWARD, BACKWARD):
        members = sequence_members(candidate_index, len(database), length, stride, direction, opposite_offset)
        if members is None:
            continue
        candidate = stack_sequence(database, members)
        distance, yaw = _compare_stacks(recognizer, query, candidate)
        if best is None or distance < best[0]:
            best = (distance, yaw, direction)
    if best is None:
        distance, yaw = recognizer.compare(queries[query_index], database[candidate_index])
        return distance, yaw, FORWARD
    return best


def _compare_stacks(recognizer: Recognizer, query: np.ndarray, candidate: np.ndarray) -> tuple[float, float | None]:
    results = [recognizer.compare(q, c) for q, c in zip(query, candidate)]
    return float(np.mean([d for d, _ in results])), results[-1][1]
