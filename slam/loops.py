"""Loop closure: retrieve candidates, check temporal consistency, verify by ICP.

Every candidate the recognizer proposes becomes a ``LoopEdge`` with its decision and the
reason, so reports can show what was rejected and why.
"""

from __future__ import annotations

import numpy as np

from slam.config import LoopConfig
from slam.geometry import rotation_angle, yaw_rotation
from slam.registration import align_clouds, competing_fit, prepare_cloud, too_far_apart
from slam.retrieval import KeyIndex
from slam.sequences import compare_sequences
from slam.types import Keyframe, LoopEdge, Recognizer


class LoopDetector:
    """Feeds keyframes in order; returns the candidates each one raises, decided."""

    _PREPARED_KEPT = 16  # Open3D clouds of verified places kept for the next queries

    def __init__(self, config: LoopConfig, recognizer: Recognizer) -> None:
        self.config = config
        self.recognizer = recognizer
        self.keyframes: list[Keyframe] = []
        self._index: KeyIndex | None = None
        self._indexed = 0
        # Per query keyframe: the match ids of its candidates under the distance threshold.
        self._history: dict[int, list[int]] = {}
        self._accepted: list[LoopEdge] = []
        # Keyframe descriptors by id, for recognizers that match sequences of places.
        self._descriptors: list[np.ndarray] = []
        # Open3D clouds of recently verified places: preparing (voxels, normals) costs more
        # than the ICP itself, and consecutive queries keep verifying against the same few.
        self._prepared: dict[int, object] = {}

    def _prepared_cloud(self, keyframe: Keyframe):
        cloud = self._prepared.pop(keyframe.id, None)
        if cloud is None:
            cloud = prepare_cloud(keyframe.place.points, self.config.verification)
        self._prepared[keyframe.id] = cloud  # re-inserted: most recently used last
        while len(self._prepared) > self._PREPARED_KEPT:
            del self._prepared[next(iter(self._prepared))]
        return cloud

    def _index_old_keyframes(self, travel: float) -> None:
        # A keyframe becomes searchable once the robot has travelled far enough from it:
        # recent places overlap trivially and are not loops.
        while self._indexed < len(self.keyframes) and (
            travel - self.keyframes[self._indexed].travel > self.config.exclude_recent
        ):
            old = self.keyframes[self._indexed]
            key = self.recognizer.retrieval_key(old.descriptor)
            if self._index is None:
                self._index = KeyIndex(len(key))
            self._index.add(old.id, key)
            self._indexed += 1

    def _ranked_candidates(self, keyframe: Keyframe) -> list[tuple[int, float, float | None]]:
        if self._index is None:
            return []
        key = self.recognizer.retrieval_key(keyframe.descriptor)
        ranked = []
        for match_id, _ in self._index.search(key, self.config.top_k):
            # With sequence_length == 0 this is the recognizer's own compare of the two places.
            distance, yaw, _ = compare_sequences(
                self.recognizer, self._descriptors, keyframe.id, self._descriptors, match_id
            )
            ranked.append((match_id, distance, yaw))
        ranked.sort(key=lambda item: item[1])
        return ranked

    def _temporally_consistent(self, query_id: int, match_id: int) -> bool:
        """True when the previous k-1 queries matched along a sequence through ``match_id``
        (same direction: match ids decreasing with them; opposite direction: increasing)."""
        k = self.config.temporal_consistency
        if k <= 1:
            return True
        tolerance = self.config.consistency_tolerance
        for direction in (1, -1):
            if all(
                any(
                    abs(previous - (match_id - direction * step)) <= tolerance + step // 2
                    for previous in self._history.get(query_id - step, [])
                )
                for step in range(1, k)
            ):
                return True
        return False

    def add(self, keyframe: Keyframe) -> list[LoopEdge]:
        self.keyframes.append(keyframe)
        self._descriptors.append(keyframe.descriptor)
        self._index_old_keyframes(keyframe.travel)
        ranked = self._ranked_candidates(keyframe)
        close = [c for c in ranked if c[1] <= self.config.max_descriptor_distance]
        self._history[keyframe.id] = [match_id for match_id, _, _ in close]
        if not close:
            return []
        # The gates below accept a loop only within `reach` of where odometry puts the match,
        # so the best candidate worth verifying is the best one inside that reach.
        feasible = [c for c in close if self._odometry_separation(keyframe, c[0]) <= self._reach(keyframe, c[0])]
        if not feasible:
            return [self._edge(keyframe, close[0], "too far apart by odometry")]
        if not self._temporally_consistent(keyframe.id, feasible[0][0]):
            return [self._edge(keyframe, feasible[0], "temporally inconsistent")]
        # Neighbouring places look alike to any descriptor (they share most of their scans):
        # among the near-ties, verify the one odometry puts closest first.
        margin = feasible[0][1] + self.config.descriptor_tie_margin
        ties = sorted((c for c in feasible if c[1] <= margin), key=lambda c: self._odometry_separation(keyframe, c[0]))
        feasible = ties + [c for c in feasible if c[1] > margin]
        edges = []
        for candidate in feasible[: self.config.verification.candidates]:
            edge = self._edge(keyframe, candidate, "")
            edges.append(edge)
            neighbour = self._accepted_neighbour(keyframe.id, candidate[0])
            if neighbour is not None:
                edge.reason = f"next to accepted loop {neighbour.query_id}-{neighbour.match_id}"
                break
            self.verify(edge, keyframe, self.keyframes[candidate[0]])
            if edge.accepted:
                self._accepted.append(edge)
                break
        return edges

    def _edge(self, query: Keyframe, candidate: tuple[int, float, float | None], reason: str) -> LoopEdge:
        match_id, distance, yaw = candidate
        return LoopEdge(
            query_id=query.id, match_id=match_id, query_stamp_ns=query.stamp_ns,
            match_stamp_ns=self.keyframes[match_id].stamp_ns, distance=distance, yaw=yaw, reason=reason,
        )

    def _accepted_neighbour(self, query_id: int, match_id: int) -> LoopEdge | None:
        spacing = self.config.min_loop_spacing
        # Accepted in keyframe order, so newest last: the search stops at the first loop whose
        # query is more than ``spacing`` back, and costs the few near ones, not every loop so far
        # (which grew with the session: quadratic over an hour in one block).
        for accepted in reversed(self._accepted):
            if accepted.query_id < query_id - spacing:
                break
            if abs(accepted.query_id - query_id) <= spacing and abs(accepted.match_id - match_id) <= spacing:
                return accepted
        return None

    def _allowed_disagreement(self, query: Keyframe, match: Keyframe) -> float:
        ver = self.config.verification
        return ver.max_odometry_disagreement + ver.drift_fraction * abs(query.travel - match.travel)

    def _reach(self, query: Keyframe, match_id: int) -> float:
        return self._allowed_disagreement(query, self.keyframes[match_id]) + self.config.verification.max_separation

    def _odometry_separation(self, query: Keyframe, match_id: int) -> float:
        return float(np.linalg.norm(query.pose[:3, 3] - self.keyframes[match_id].pose[:3, 3]))

    def verify(self, edge: LoopEdge, query: Keyframe, match: Keyframe) -> None:
        """ICP between the two places from the odometry's relative pose and, if that fits
        badly, from the descriptor's yaw; then gate on fit and on agreement with odometry.

        Odometry drifts slowly, so a loop that moves a place further than the drift allows
        is an alias (the next orchard row, the twin corridor), however well ICP fits it.
        """
        ver = self.config.verification
        odometry_relative = np.linalg.inv(match.pose) @ query.pose
        allowed = self._allowed_disagreement(query, match)
        # Odometry's guess first (cheap: it starts close); the descriptor's yaw only when that
        # fit is poor, which is when drift or a turned revisit put odometry off.
        source, target = self._prepared_cloud(query), self._prepared_cloud(match)
        # Most candidates in an orchard are the neighbouring aisle, where odometry and ICP's
        # first stage agree that the places are a row apart: the finer stages could only
        # refine that to reject it, so ICP stops after that stage.
        alignment = align_clouds(
            source, target, odometry_relative, ver,
            too_far_apart(ver.max_separation + ver.separation_margin, ver.separation_margin),
        )
        if alignment.fitness < ver.min_fitness and edge.yaw is not None:
            from_yaw = align_clouds(source, target, yaw_rotation(edge.yaw), ver)
            alignment = max(alignment, from_yaw, key=lambda result: result.fitness)
        edge.fitness, edge.rmse = alignment.fitness, alignment.rmse
        edge.transform, edge.information = alignment.transform, alignment.information

        def geometry_refusal(transform: np.ndarray) -> str | None:
            """Why the gates on where a measurement puts the places refuse it, or None."""
            disagreement = np.linalg.inv(odometry_relative) @ transform
            offset = float(np.linalg.norm(disagreement[:3, 3]))
            turn = float(np.degrees(rotation_angle(disagreement)))
            separation = float(np.linalg.norm(transform[:3, 3]))
            if separation > ver.max_separation:
                return f"places {separation:.1f} m apart > {ver.max_separation:.1f} m"
            if offset > allowed:
                return f"odometry disagrees by {offset:.2f} m > {allowed:.2f} m"
            if turn > ver.max_rotation_disagreement_deg:
                return f"odometry disagrees by {turn:.0f} deg"
            return None

        refusal = geometry_refusal(alignment.transform)
        if refusal is not None and refusal.startswith("places"):
            edge.reason = refusal
        elif alignment.fitness < ver.min_fitness:
            edge.reason = f"fitness {alignment.fitness:.2f} < {ver.min_fitness:.2f}"
        elif alignment.rmse > ver.max_rmse:
            edge.reason = f"rmse {alignment.rmse:.3f} > {ver.max_rmse:.3f}"
        elif refusal is not None:
            edge.reason = refusal
        elif (competitor := competing_fit(
            source, target, alignment, ver, admissible=lambda transform: geometry_refusal(transform) is None,
        )) is not None:
            edge.reason = competitor
        else:
            edge.accepted = True
            edge.reason = "accepted"
