"""Relocalization against a map database: where in the saved map is the sensor now?

Two layers:

* ``MapLocalizer`` works on places (a keyframe's accumulated cloud and its odometry pose) and
  runs the state machine. While **lost**, every new place is a *global search*: descriptor
  retrieval (faiss top-K, re-ranked by the recognizer's own distance), ICP of the best
  candidates against the database place clouds from the descriptor's yaw, and the gates:
  separation, fitness, RMSE, *structure fitness* (the share of the query's points on
  non-horizontal surfaces that find the map: ground fits anywhere), *fine* structure fitness
  at half the inlier distance (global fixes only: a twin orchard block fits the coarser
  gates), and an ambiguity test (another candidate almost as good in fine fitness putting
  the sensor elsewhere means a repetitive scene: no fix). ``confirmations`` agreeing fixes
  make a **lock**; a fresh lock is on probation until the next place confirms it. While
  **tracking**, the map pose is the odometry pose moved by the lock's correction (no ICP),
  and every ``reverify_distance`` metres the current place is checked by ICP against the
  nearest map places, from the tracked pose; a check that fits updates the correction,
  ``max_failures`` failed checks in a row (one on probation) drop the lock (a wrong lock or a
  part of the world the map does not hold) and global search starts again.
* ``ScanRelocalizer`` feeds it from scans: the odometry and the keyframe/place tracker of
  ``map build`` (``make_odometry`` of the database's config), so query places look like map
  places.

Measured gate values: docs/relocalization.md.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from slam.config import LoopmapConfig, RelocalizationConfig, VerificationConfig
from slam.database import MapDatabase
from slam.errors import InputError
from slam.geometry import rotation_angle, yaw_rotation
from slam.registration import align_clouds, ensure_normals, prepare_cloud
from slam.types import Place, RecognizerFactory, Scan

if TYPE_CHECKING:
    from slam.odometry import OdometryStep

LOCALIZED, LOST = "localized", "lost"


@dataclass
class Match:
    """An ICP verification of a query place against database keyframe ``row``."""

    row: int
    fitness: float
    structure_fitness: float  # the same over the query's non-horizontal points only
    fine_fitness: float  # structure points within half the inlier distance (global fixes gate on it)
    rmse: float
    pose: np.ndarray  # the query place's pose in the map frame this match gives
    transform: np.ndarray  # query place -> database place
    information: np.ndarray
    accepted: bool
    reason: str
    descriptor_distance: float | None = None


@dataclass
class PlaceResult:
    """What one place did to the state machine."""

    status: str  # LOCALIZED or LOST, after this place
    event: str  # "" (tracked, nothing checked), "search: ...", "fix ...", "locked", "checked", ...
    match: Match | None = None  # the match that decided it, if ICP ran
    seconds: float = 0.0


@dataclass
class _Fix:
    odometry_pose: np.ndarray
    pose: np.ndarray
    travel: float
    row: int


class MapLocalizer:
    """The relocalization state machine over places (see the module docstring)."""

    def __init__(
        self,
        database: MapDatabase,
        config: RelocalizationConfig,
        verification: VerificationConfig,
        recognizer: str | None = None,
        *,
        restore: RecognizerFactory,
    ) -> None:
        """``recognizer``: the stored recognizer to search with (default: the configured one,
        else the database's default); ``restore`` rebuilds it (``descriptors.from_state``)."""
        name = recognizer or config.recognizer or database.default_recognizer
        if name not in database.recognizers:
            raise InputError(
                f"the database holds no '{name}' descriptors (it has: {', '.join(sorted(database.recognizers))})"
            )
        self.database = database
        self.config = config
        self.verification = verification
        self.recognizer_name = name
        self.entry = database.recognizers[name]
        self.recognizer = self.entry.recognizer(restore)
        self.positions = database.poses[:, :3, 3]
        self.correction: np.ndarray | None = None  # map <- query odometry frame, while locked
        self.failures = 0
        self._checked_at = 0.0
        self._fixes: list[_Fix] = []
        self._probation = False
        self._targets: dict[int, object] = {}
        self.accepted: list[tuple[int, Match]] = []  # (query place id, match) of every accepted check/fix

    @property
    def localized(self) -> bool:
        return self.correction is not None

    def pose(self, odometry_pose: np.ndarray) -> np.ndarray | None:
        """Map pose of an odometry pose while locked, else None."""
        return None if self.correction is None else self.correction @ odometry_pose

    def add_place(
        self, place_id: int, odometry_pose: np.ndarray, travel: float, place: Place,
        descriptor: np.ndarray | None = None,
    ) -> PlaceResult:
        """Feed the next place of the query (``travel``: metres driven so far); with
        ``descriptor`` given (a database's own), the recognizer is not run."""
        start = time.perf_counter()
        if self.localized and travel - self._checked_at < self.config.reverify_distance:
            result = PlaceResult(LOCALIZED, "")
        else:
            query = _QueryCloud(place, self.verification, self.config.horizontal_normal_z)
            if self.localized:
                result = self._check(place_id, odometry_pose, travel, query)
            else:
                result = self._search(place_id, odometry_pose, travel, query, descriptor)
        result.seconds = time.perf_counter() - start
        return result

    # -- lost: global search ------------------------------------------------------------------
    def candidates(self, place: Place, descriptor: np.ndarray | None = None) -> list[tuple[int, float, float | None]]:
        """(row, descriptor distance, yaw) of the best retrieved map places, best first, at
        most one per ``alias_distance``: neighbouring keyframes share their local map, so a
        second one there would only repeat the same ICP."""
        if descriptor is None:
            descriptor = self.recognizer.describe(place)
        key = self.recognizer.retrieval_key(descriptor)
        ranked = []
        for row, _ in self.entry.search_index().search(key, self.config.top_k):
            distance, yaw = self.recognizer.compare(descriptor, self.entry.descriptors[row])
            if distance <= self.config.max_descriptor_distance:
                ranked.append((row, float(distance), yaw))
        ranked.sort(key=lambda item: item[1])
        distinct: list[tuple[int, float, float | None]] = []
        for candidate in ranked:
            position = self.positions[candidate[0]]
            if all(np.linalg.norm(position - self.positions[kept[0]]) > self.config.alias_distance for kept in distinct):
                distinct.append(candidate)
            if len(distinct) == self.config.candidates:
                break
        return distinct

    def _search(
        self, place_id: int, odometry_pose: np.ndarray, travel: float, query: "_QueryCloud",
        descriptor: np.ndarray | None,
    ) -> PlaceResult:
        ranked = self.candidates(query.place, descriptor)
        if not ranked:
            return PlaceResult(LOST, "search: no place within the descriptor distance")
        matches = []
        for row, distance, yaw in ranked:
            initial = yaw_rotation(yaw if yaw is not None else 0.0)
            match = self._verify(row, query, initial)
            match.descriptor_distance = distance
            # Without a tracked pose to agree with, a fix must fit the map closely and in its
            # details: a corridor 60 m on, the next tree in the row or a twin orchard block
            # (same rows, other trees) pass the gates a check uses (docs/relocalization.md).
            if match.accepted and match.structure_fitness < self.config.min_fix_structure_fitness:
                match.accepted = False
                match.reason = (
                    f"structure fitness {match.structure_fitness:.2f} < {self.config.min_fix_structure_fitness:.2f} for a fix"
                )
            elif match.accepted and match.fine_fitness < self.config.min_fine_fitness:
                match.accepted = False
                match.reason = f"fine fitness {match.fine_fitness:.2f} < {self.config.min_fine_fitness:.2f}"
            matches.append(match)
        passed = [m for m in matches if m.accepted]
        if not passed:
            best = max(matches, key=lambda m: m.structure_fitness)
            return PlaceResult(LOST, f"search: {best.reason}", best)
        # Fine fitness ranks fixes (the structure fitness of good ones saturates at 1 against
        # a local map); a rival is a candidate elsewhere that fits the structure too and
        # comes within the margin in the details.
        best = max(passed, key=lambda m: m.fine_fitness)
        for other in matches:
            apart = float(np.linalg.norm(other.pose[:3, 3] - best.pose[:3, 3]))
            close_call = (
                other.structure_fitness >= self.config.min_structure_fitness
                and other.fine_fitness >= best.fine_fitness - self.config.ambiguity_margin
            )
            if apart > self.config.alias_distance and close_call:
                best.reason = f"ambiguous: keyframes {best.row} and {other.row} put it {apart:.1f} m apart"
                return PlaceResult(LOST, f"search: {best.reason}", best)
        return self._confirm(place_id, odometry_pose, travel, best)

    def _confirm(self, place_id: int, odometry_pose: np.ndarray, travel: float, match: Match) -> PlaceResult:
        """Lock once ``confirmations`` fixes agree: each earlier fix, carried to this place by
        odometry, must land within ``confirmation_tolerance`` of this one."""
        cfg = self.config
        # Odometry is trusted over a few place lengths only; older fixes no longer vouch.
        horizon = 10.0 * max(cfg.reverify_distance, 1.0)
        self._fixes = [f for f in self._fixes if travel - f.travel <= horizon]
        agreeing = []
        for fix in self._fixes:
            carried = fix.pose @ np.linalg.inv(fix.odometry_pose) @ odometry_pose
            if np.linalg.norm(carried[:3, 3] - match.pose[:3, 3]) <= cfg.confirmation_tolerance:
                agreeing.append(fix)
        self._fixes.append(_Fix(odometry_pose.copy(), match.pose.copy(), travel, match.row))
        if len(agreeing) + 1 < cfg.confirmations:
            return PlaceResult(LOST, f"fix {len(agreeing) + 1}/{cfg.confirmations} at keyframe {match.row}", match)
        self.correction = match.pose @ np.linalg.inv(odometry_pose)
        self.failures = 0
        # On probation until the next place confirms it: that check comes at once and one
        # failure drops the lock.
        self._checked_at = -np.inf
        self._probation = True
        self._fixes = []
        self.accepted.append((place_id, match))
        return PlaceResult(LOCALIZED, f"locked at keyframe {match.row}", match)

    # -- tracking: periodic checks --------------------------------------------------------------
    def _check(self, place_id: int, odometry_pose: np.ndarray, travel: float, query: "_QueryCloud") -> PlaceResult:
        predicted = self.correction @ odometry_pose
        distances = np.linalg.norm(self.positions - predicted[:3, 3], axis=1)
        within = [int(r) for r in np.argsort(distances) if distances[r] <= self.config.search_radius]
        # A local map already prepared around a keyframe this close serves as well (it spans
        # local_map_radius): check against it first and save building another.
        cached = [r for r in within if r in self._targets]
        near = (cached + [r for r in within if r not in self._targets])[: self.config.candidates]
        self._checked_at = travel
        match = None
        for row in near:
            initial = np.linalg.inv(self.database.poses[row]) @ predicted
            candidate = self._verify(row, query, initial)
            jump = float(np.linalg.norm(candidate.pose[:3, 3] - predicted[:3, 3]))
            if candidate.accepted and jump > self.config.max_jump:
                candidate.accepted = False
                candidate.reason = f"moves the tracked pose {jump:.2f} m > {self.config.max_jump:.2f} m"
            if match is None or candidate.structure_fitness > match.structure_fitness or candidate.accepted:
                match = candidate
            if candidate.accepted:
                break
        if match is not None and match.accepted:
            self.correction = match.pose @ np.linalg.inv(odometry_pose)
            self.failures = 0
            self._probation = False
            self.accepted.append((place_id, match))
            return PlaceResult(LOCALIZED, f"checked against keyframe {match.row}", match)
        self.failures += 1
        reason = match.reason if match is not None else f"no map keyframe within {self.config.search_radius:.1f} m"
        if self.failures >= self.config.max_failures or self._probation:
            self.correction = None
            self.failures = 0
            self._probation = False
            return PlaceResult(LOST, f"lost: {reason}", match)
        return PlaceResult(LOCALIZED, f"check failed ({self.failures}/{self.config.max_failures}): {reason}", match)

    def _target(self, row: int):
        """The map around keyframe ``row``, in its frame, prepared for ICP: the places of every
        keyframe within ``local_map_radius`` (any session). One place alone only holds what
        the sensor saw on the way *to* that keyframe; a query driving the other way (or
        sideways through a junction) sees what the places further on hold. Cached: tracking
        checks the same few map places over and over."""
        cloud = self._targets.pop(row, None)
        if cloud is None:
            from slam.geometry import transform_points

            distances = np.linalg.norm(self.positions - self.positions[row], axis=1)
            near = np.argsort(distances)[: self.config.local_map_places]
            near = near[distances[near] <= self.config.local_map_radius]
            inverse = np.linalg.inv(self.database.poses[row])
            points = np.concatenate([
                transform_points(inverse @ self.database.poses[k], self.database.place(int(k))) for k in near
            ])
            cloud = prepare_cloud(points, self.verification)
        self._targets[row] = cloud
        while len(self._targets) > 16:
            self._targets.pop(next(iter(self._targets)))
        return cloud

    def _verify(self, row: int, query: "_QueryCloud", initial: np.ndarray) -> Match:
        import open3d as o3d

        target = self._target(row)
        alignment = align_clouds(query.cloud, target, initial, self.verification)
        pose = self.database.poses[row] @ alignment.transform
        # The query may sit anywhere in the local map, not only next to its centre keyframe.
        separation = float(np.linalg.norm(alignment.transform[:3, 3]))
        structure = fine = 0.0
        if query.structure_points >= self.config.min_structure_points:
            evaluate = o3d.pipelines.registration.evaluate_registration
            inlier = float(self.verification.inlier_distance)
            structure = float(evaluate(query.structure, target, inlier, alignment.transform).fitness)
            fine = float(evaluate(query.structure, target, inlier / 2.0, alignment.transform).fitness)
        cfg = self.config
        reason = "accepted"
        if separation > cfg.local_map_radius:
            reason = f"{separation:.1f} m from keyframe {row} > local map radius {cfg.local_map_radius:.1f} m"
        elif query.structure_points < cfg.min_structure_points:
            reason = f"only {query.structure_points} non-horizontal points < {cfg.min_structure_points}"
        elif structure < cfg.min_structure_fitness:
            reason = f"structure fitness {structure:.2f} < {cfg.min_structure_fitness:.2f}"
        elif alignment.fitness < cfg.min_fitness:
            reason = f"fitness {alignment.fitness:.2f} < {cfg.min_fitness:.2f}"
        elif alignment.rmse > cfg.max_rmse:
            reason = f"rmse {alignment.rmse:.3f} > {cfg.max_rmse:.3f}"
        return Match(
            row=row, fitness=alignment.fitness, structure_fitness=structure, fine_fitness=fine, rmse=alignment.rmse,
            pose=pose, transform=alignment.transform, information=alignment.information,
            accepted=reason == "accepted", reason=reason,
        )


class _QueryCloud:
    """A query place prepared once for all the alignments it takes part in, with the subset
    of its points on non-horizontal surfaces (normal |z| below ``horizontal_normal_z``).

    Ground and ceilings fit wherever the sensor is; in an orchard row or a corridor the
    neighbouring aisle fits them as well as the true one, so the share of *structure*
    points (trunks, canopy, walls) that find the map is what tells the two apart (measured:
    0.9-1.0 at the true place, 0.1-0.5 one aisle off, against 0.7-0.9 and 0.6-0.75 for the
    plain fitness).
    """

    def __init__(self, place: Place, verification: VerificationConfig, horizontal_normal_z: float) -> None:
        self.place = place
        self.cloud = ensure_normals(prepare_cloud(place.points, verification), verification)
        upright = np.abs(np.asarray(self.cloud.normals)[:, 2]) < horizontal_normal_z
        indices = np.nonzero(upright)[0]
        self.structure = self.cloud.select_by_index(indices)
        self.structure_points = int(len(indices))


@dataclass
class ScanResult:
    """One query scan: its status, map pose (while localized) and what was checked."""

    index: int
    stamp_ns: int
    status: str
    pose: np.ndarray | None
    odometry_pose: np.ndarray
    event: str = ""
    match: Match | None = None
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    stage_seconds: dict[str, float] = field(default_factory=dict)  # odometry, places, localization
    stage_cpu_seconds: dict[str, float] = field(default_factory=dict)  # the same in process CPU time


class ScanRelocalizer:
    """Query scans in, map poses out: odometry + places as in ``map build`` + ``MapLocalizer``."""

    def __init__(
        self, database: MapDatabase, config: LoopmapConfig, recognizer: str | None = None, *, restore: RecognizerFactory
    ) -> None:
        from slam.keyframes import KeyframeTracker
        from slam.odometry import make_odometry

        self.config = config
        self.odometry = make_odometry(config)
        self.tracker = KeyframeTracker(config.keyframes, config.mapping.voxel_size)
        self.localizer = MapLocalizer(
            database, config.relocalization, config.loops.verification, recognizer, restore=restore
        )
        self._odometry_seconds = [0.0, 0.0]  # wall and CPU, since the last scan with a result

    def add(self, scan: Scan) -> list[ScanResult]:
        """The results of the scans whose odometry is known now (``OdometryStream.add``):
        none while this one waits to be interpolated or has too few points, else this one's
        and those of the scans that waited for it."""
        return self._results(lambda: self.odometry.add(scan))

    def finish(self) -> list[ScanResult]:
        """The results of the scans still waiting at the end of the query."""
        return self._results(self.odometry.finish)

    def _results(self, odometry_call: Callable[[], list]) -> list[ScanResult]:
        start, cpu_start = time.perf_counter(), time.process_time()
        ready = [(scan, step) for scan, step in odometry_call() if step is not None]
        self._odometry_seconds[0] += time.perf_counter() - start
        self._odometry_seconds[1] += time.process_time() - cpu_start
        if not ready:
            return []
        # The odometry's time since the last results is shared by the scans it made ready
        # (a scan left out to be interpolated costs little, the registered one after it all).
        wall, cpu = (seconds / len(ready) for seconds in self._odometry_seconds)
        self._odometry_seconds = [0.0, 0.0]
        return [self._locate(scan, step, wall, cpu) for scan, step in ready]

    def _locate(self, scan: Scan, step: OdometryStep, odometry_seconds: float, odometry_cpu_seconds: float) -> ScanResult:
        start, cpu_start = time.perf_counter(), time.process_time()
        keyframe = self.tracker.add_sweep(scan.index, scan.stamp_ns, step.pose, step.sweep)
        places_done, places_cpu = time.perf_counter(), time.process_time()
        event, match = "", None
        if keyframe is not None:
            result = self.localizer.add_place(keyframe.id, keyframe.pose, keyframe.travel, keyframe.place)
            event, match = result.event, result.match
            self._forget_old_places()
        pose = self.localizer.pose(step.pose)
        end, end_cpu = time.perf_counter(), time.process_time()
        return ScanResult(
            index=scan.index, stamp_ns=scan.stamp_ns, status=LOCALIZED if pose is not None else LOST,
            pose=pose, odometry_pose=step.pose, event=event, match=match,
            seconds=odometry_seconds + end - start, cpu_seconds=odometry_cpu_seconds + end_cpu - cpu_start,
            stage_seconds={
                "odometry": odometry_seconds, "places": places_done - start, "localization": end - places_done,
            },
            stage_cpu_seconds={
                "odometry": odometry_cpu_seconds, "places": places_cpu - cpu_start,
                "localization": end_cpu - places_cpu,
            },
        )

    def _forget_old_places(self) -> None:
        # A query may run for hours: keep only what the next places are built from (the
        # segments of the last place length) instead of every keyframe's cloud.
        tracker = self.tracker
        keyframes = tracker.keyframes
        keyframes[-1].place = None
        keep_from = tracker.travel - 2.0 * self.config.keyframes.place_length
        while tracker.segments and keyframes[tracker.segments[0].keyframe_id].travel < keep_from:
            tracker.segments.pop(0)


def map_alignment(database: MapDatabase, reference: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(4,4) rigid transform from the database's map frame into the frame of ``reference``
    (stamps_ns, poses: the mapping session's ground truth or reference trajectory in any
    frame), fitted (Umeyama) on the first session's keyframe positions.

    Query errors measured after this alignment are errors against the map as it was built
    (a map anchored 0.8 degrees off at its first scan puts every true pose 0.3 m away 25 m
    on, however well relocalization does); without it (``first_scan_alignment``) they add
    the map's own error.
    """
    from slam.evaluation import associate, umeyama

    rows = np.nonzero(database.sessions == 0)[0]
    est, ref = associate(database.stamps_ns[rows], reference[0])
    if len(est) < 3:
        raise ValueError(f"only {len(est)} map keyframes have a reference pose: cannot align")
    return umeyama(database.poses[rows[est], :3, 3], reference[1][ref, :3, 3])


def first_scan_alignment(database: MapDatabase, reference: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """The map frame in the reference frame by definition: the reference pose of the map's
    first keyframe (= its first scan) times the inverse of the map pose there."""
    from slam.evaluation import associate

    est, ref = associate(database.stamps_ns[:1], reference[0])
    if not len(est):
        raise ValueError("the map's first keyframe has no reference pose")
    return reference[1][ref[0]] @ np.linalg.inv(database.poses[0])


def pose_errors(estimated: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (deg) errors of (K,4,4) poses against (K,4,4) truth."""
    translation = np.linalg.norm(estimated[:, :3, 3] - truth[:, :3, 3], axis=1)
    rotation = np.array([np.degrees(rotation_angle(np.linalg.inv(t) @ e)) for e, t in zip(estimated, truth)])
    return translation, rotation.reshape(-1)
