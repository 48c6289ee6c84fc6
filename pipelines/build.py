"""`map build`: a bag in, a corrected map, trajectories, loops and a summary out.

The steps run in a fixed order, each visible in ``BuildPipeline.run``:
read + odometry + keyframes + loop detection (one streaming pass over the scans), pose-graph
optimization, trajectory correction, writing the trajectories and loops, map assembly, writing
the map, map.db and the summary, and the report (``pipelines.report``).
"""

from __future__ import annotations

import json
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from slam.config import LoopmapConfig
from slam.errors import InputError
from slam.geometry import rotation_angle
from slam.types import SourceInfo

def default_output_dir(input_path: Path) -> Path:
    """``<input>_loopmap`` beside the input (a bag folder, a bag file or a scan folder)."""
    input_path = Path(input_path).absolute()
    stem = input_path.stem if input_path.is_file() else input_path.name
    return input_path.parent / f"{stem}_loopmap"


class StageTimer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    @contextmanager
    def __call__(self, stage: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] += time.perf_counter() - start


class BuildPipeline:
    def __init__(
        self,
        input_path: Path,
        config: LoopmapConfig,
        out_dir: Path,
        ground_truth: Path | None = None,
        force: bool = False,
        progress: bool = True,
        report: bool = True,
        scan_range: tuple[int | None, int | None, int | None] | tuple[int | None, int | None] | None = None,
    ) -> None:
        from descriptors import make_recognizer
        from pipelines.output import check_output_dir
        from slam.io import open_source
        from slam.trajectory import read_tum

        self.config = config
        self.out_dir = Path(out_dir)
        self.force = force
        self.progress = progress
        self.report = report
        check_output_dir(self.out_dir, force)
        self.ground_truth_path = Path(ground_truth).absolute() if ground_truth is not None else None
        self.ground_truth = read_tum(ground_truth) if ground_truth is not None else None
        self.source = open_source(
            input_path, topic=config.input.topic, scan_range=tuple(scan_range) if scan_range is not None else None
        )
        from slam.io.gnss import read_gnss  # NavSatFix fixes: docs/gnss.md

        self.gnss_fixes = read_gnss(self.source, config.gnss.topic) if config.gnss.enabled else None
        try:
            self.recognizer = make_recognizer(config.recognizer.name, config.recognizer.options)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"recognizer: {exc}".replace("\n", " ")) from None
        # (registry name, recognizer) stored in map.db: the mapping one, then the extra ones.
        self.database_recognizers = [(config.recognizer.name, self.recognizer)]
        for name in config.database.recognizers:
            if name in (entry[0] for entry in self.database_recognizers):
                continue
            try:
                self.database_recognizers.append((name, make_recognizer(name)))
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(f"database.recognizers: {exc}".replace("\n", " ")) from None
        self.timer = StageTimer()
        from slam.scan_records import ScanRecords

        # Per registered scan: stamp, index, odometry pose, constraint, fit (the properties
        # below), as numpy columns: an hour's bag has 36,000 of them.
        self.scan_records = ScanRecords()
        self.skipped_scans = 0
        self.too_few_points_note: str | None = None  # the warning for the skipped scans
        self.loops = []
        self.odometry_shapes: list[np.ndarray | None] = []  # per keyframe, see OdometryUncertainty
        self.layer_calibration: list[dict] = []  # per recognizer whose layers this session chose

    @property
    def scan_stamps(self) -> list[int]:
        return self.scan_records.stamps

    @property
    def scan_indices(self) -> list[int]:
        return self.scan_records.indices

    @property
    def scan_poses(self) -> np.ndarray:
        """(N,4,4) odometry poses of the registered scans."""
        return self.scan_records.poses

    @property
    def scan_constraints(self) -> list:
        """Per scan: slam.odometry.degeneracy.ScanConstraint or None."""
        return self.scan_records.constraints

    @property
    def scan_fits(self) -> list[tuple[float | None, float | None]]:
        """Per scan: inlier share, guess deviation (None: not measured)."""
        return self.scan_records.fits

    # -- the steps, in order -------------------------------------------------------------
    def run(self) -> dict:
        from pipelines.output import staged_output_dir
        from slam.cloud_files import CloudFiles
        from slam.memory import release_free_memory

        start = time.perf_counter()
        with staged_output_dir(self.out_dir, self.force) as staging:
            # The keyframes' map segments and places wait on disk, in the staging folder, for
            # the map assembly and map.db, so that they go with it however the build ends
            # (SIGKILL included) and the build's memory does not grow with the bag
            # (slam.cloud_files); each is removed once used, before the folder is the output.
            self.segment_folder = staging / ".segments"
            self.place_files = CloudFiles(staging / ".places")
            self._track()
            release_free_memory()  # the tracking's clouds, odometry and loop detector
            self._assess_odometry()
            self._optimize()
            self._correct_trajectory()
            self._diagnose()
            self._write_trajectories_and_loops(staging)
            self._assemble_map()
            release_free_memory()  # the map segments and their merging
            self.wall_time = time.perf_counter() - start
            self._write_map_and_summary(staging)
            self.place_files.remove()  # in map.db now; the keyframes' places are unreadable from here on
            if self.report:
                self._write_report(staging)
        return self.summary

    def _track(self) -> None:
        """One pass over the scans: reading, odometry (``slam.odometry.make_odometry``),
        keyframes, places and loop candidates, scan by scan."""
        from slam.keyframes import KeyframeTracker
        from slam.loops import LoopDetector
        from slam.odometry import make_odometry
        from slam.odometry.degeneracy import OdometryUncertainty, scan_constraint
        from slam.cloud_files import SegmentFiles, StoredPlace
        from slam.memory import release_free_memory

        odometry = make_odometry(self.config)
        uncertainty = OdometryUncertainty(self.config.graph.max_odometry_inflation)
        self.tracker = KeyframeTracker(self.config.keyframes, self.config.mapping.voxel_size,
                                       segments=SegmentFiles(self.segment_folder))
        detector = LoopDetector(self.config.loops, self.recognizer)
        # Recognizers whose effective layers this session chooses (``needs_calibration``) keep
        # each place's layer stack until the session is tracked; the mapping one's loops are
        # then detected over the keyframes in the same order (see _calibrate).
        stacks: dict[str, list[np.ndarray]] = {
            name: [] for name, recognizer in self.database_recognizers if getattr(recognizer, "needs_calibration", False)
        }
        deferred = self.database_recognizers[0][0] in stacks
        # Described, a place is only needed for ICP verification and map.db, which both
        # voxelize it coarser: it is kept at that voxel, on disk (StoredPlace).
        kept_place_voxel = min(self.config.loops.verification.voxel_size, self.config.database.place_voxel_size)
        scans = iter(self.source)
        with self._progress_bar() as advance:
            while True:
                with self.timer("read"):
                    scan = next(scans, None)
                with self.timer("odometry"):
                    ready = odometry.add(scan) if scan is not None else odometry.finish()
                for done, step in ready:
                    advance()
                    if step is None:  # too few points: counted by the odometry stream
                        continue
                    self.scan_records.append(
                        done.stamp_ns, done.index, step.pose,
                        None if step.information is None
                        else scan_constraint(step.information, step.pose, self.config.odometry.degenerate_ratio),
                        (step.inlier_share, step.guess_deviation),
                    )
                    uncertainty.add(step.pose, step.information)
                    with self.timer("keyframes"):  # deskewing the scan included
                        keyframe = self.tracker.add_sweep(done.index, done.stamp_ns, step.pose, step.sweep)
                    if keyframe is None:
                        continue
                    self.odometry_shapes.append(uncertainty.take(keyframe.pose))
                    with self.timer("recognition"):
                        for position, (name, recognizer) in enumerate(self.database_recognizers):
                            if name in stacks:
                                stacks[name].append(recognizer.layer_stack(keyframe.place.points).astype(np.float32))
                            elif position == 0:
                                keyframe.descriptor = recognizer.describe(keyframe.place)
                            else:
                                keyframe.stored_descriptors[name] = recognizer.describe(keyframe.place)
                    keyframe.place = StoredPlace(keyframe.place.thinned(kept_place_voxel), self.place_files, keyframe.id)
                    if not deferred:
                        with self.timer("loops"):
                            self.loops.extend(detector.add(keyframe))
                    # Each keyframe frees the clouds that made it and its loops' alignments, among
                    # what is kept: what lay free between them was a long build's growth.
                    release_free_memory()
                if scan is None:
                    break
        with self.timer("keyframes"):
            self.tracker.finish()
        self.skipped_scans = odometry.too_few
        self.too_few_points_note = odometry.too_few_points_note()
        if not len(self.scan_records):
            raise InputError(
                f"no scan in {self.source.info.path} has {self.config.input.min_points} or more valid points"
            )
        if stacks:
            self._calibrate(stacks)
        if deferred:
            with self.timer("loops"):
                for keyframe in self.tracker.keyframes:
                    self.loops.extend(detector.add(keyframe))

    def _calibrate(self, stacks: dict[str, list[np.ndarray]]) -> None:
        """Choose the effective layers of the recognizers in ``stacks`` on this session
        (``fit_stacks``: the SSIM triplet selection, positives revisits by odometry at least
        a place's length of travel apart) and describe every keyframe with them. A session
        without a revisit keeps the recognizer's default layers, with a warning; the choice
        is in each recognizer's state in map.db and in summary.json's ``layer_calibration``."""
        import sys

        from descriptors.layer_selection import calibration_gap

        positions = np.stack([keyframe.pose[:3, 3] for keyframe in self.tracker.keyframes])
        for position, (name, recognizer) in enumerate(self.database_recognizers):
            if name not in stacks:
                continue
            with self.timer("recognition"):
                entry: dict = {"recognizer": name, "chosen": True}
                try:
                    selection = recognizer.fit_stacks(
                        stacks[name], positions, min_index_gap=calibration_gap(self.config.keyframes)
                    )
                    entry["triplets"] = selection.triplets
                    entry["score"] = [round(float(v), 4) for v in selection.score]
                except InputError as exc:
                    entry.update(chosen=False, reason=str(exc))
                    print(f"warning: {name}: effective layers not chosen ({exc}); using layers "
                          f"{list(recognizer.layers)}", file=sys.stderr)
                entry["layers"] = [int(i) for i in recognizer.layers]
                self.layer_calibration.append(entry)
                for keyframe, stack in zip(self.tracker.keyframes, stacks.pop(name)):
                    descriptor = recognizer.describe_stack(stack.astype(np.float64))
                    if position == 0:
                        keyframe.descriptor = descriptor
                    else:
                        keyframe.stored_descriptors[name] = descriptor

    def _optimize(self) -> None:
        from pipelines.build_gnss import graph_priors
        from slam.graph import optimize

        self.keyframe_odometry = np.stack([kf.pose for kf in self.tracker.keyframes])
        with self.timer("optimization"):
            # GNSS fixes screened against the odometry, floor planes (none by default).
            self.priors = graph_priors(
                self.config, self.gnss_fixes, self.scan_stamps, self.scan_poses, self.tracker.keyframes,
                self.keyframe_odometry, self.odometry_shapes, self.tracker.segments,
            )
            self.graph = optimize(
                self.keyframe_odometry, self.loops, self.config.graph, self.config.loops.verification,
                self.odometry_shapes, positions=self.priors.positions, floor=self.priors.floor,
            )

    def _correct_trajectory(self) -> None:
        from slam.mapping import correct_scan_poses

        self.odometry_poses = self.scan_poses.copy()
        keyframe_stamps = np.array([kf.stamp_ns for kf in self.tracker.keyframes])
        with self.timer("mapping"):
            self.optimized_poses = correct_scan_poses(
                np.array(self.scan_stamps), self.odometry_poses, keyframe_stamps,
                self.keyframe_odometry, self.graph.poses,
            )

    def _assess_odometry(self) -> None:
        """Where the odometry is doubtful (``slam.health.assess_odometry``), judged before the
        graph: loops with a place made (in part) in an unreliable span are rejected
        (``reject_unsound_loops``), since nothing can check them."""
        from slam.health import assess_odometry, reject_unsound_loops
        from slam.keyframes import place_scan_windows

        degenerate = [c is not None and c.degenerate for c in self.scan_constraints]
        self.odometry_health = assess_odometry(
            self.scan_indices, self.scan_stamps, self.scan_poses, degenerate,
            inlier_share=[share for share, _ in self.scan_fits],
            guess_deviation=[deviation for _, deviation in self.scan_fits],
            resolution=self.config.mapping.voxel_size,
        )
        spans = self.odometry_health.place_spans(
            place_scan_windows(self.tracker.keyframes, self.config.keyframes.place_length)
        )
        self.unsound_loops = reject_unsound_loops(self.loops, spans)
        # Kept in map.db, so that `map merge` closes no loop on those places either.
        self.unsound_places = [bool(held) for held in spans]

    def _diagnose(self) -> None:
        """Where this build may be wrong (``slam.health``): spans of doubtful odometry, loops
        left out for them, and accepted loops the optimized graph still contradicts, told on
        stderr now and kept for summary.json, health.csv and the report."""
        import sys

        from slam.health import BuildHealth, loop_residuals
        from slam.registration import Alignment, measurement_information

        verification = self.config.loops.verification
        informations = [
            measurement_information(Alignment(e.transform, e.fitness, e.rmse, 0, e.information), verification)
            for e in self.loops if e.accepted
        ]
        self.health = BuildHealth(
            self.odometry_health,
            loop_residuals(self.graph.poses, self.loops, informations, self.graph.loop_weights),
            [(edge.query_id, edge.match_id) for edge in self.unsound_loops],
        )
        for line in self.health.warnings():
            print(f"warning: {line}", file=sys.stderr)

    def _assemble_map(self) -> None:
        from slam.mapping import assemble_map

        with self.timer("mapping"):
            self.map_points, self.map_intensity = assemble_map(
                self.tracker.segments, self.graph.poses, self.config.mapping.voxel_size
            )
        if len(self.map_points) == 0:  # e.g. coordinates of a type that rounds them all to the sensor
            raise InputError(
                f"the map of {self.source.info.path} is empty: no point of its {len(self.scan_poses)} scans "
                "is left at the map voxel"
            )
        # The segments are in the map now; the outputs still to write (map.db, the report)
        # need the places only. Clearing removes their folder from the staging folder, which
        # becomes the output.
        self.tracker.segments.clear()

    def _write_trajectories_and_loops(self, staging: Path) -> None:
        """The outputs known once the graph is optimized: all the report reads but the map
        and the summary."""
        from pipelines.build_outputs import write_degeneracy, write_health, write_loop_details, write_loops
        from slam.graph import write_g2o
        from slam.trajectory import write_tum

        stamps = np.array(self.scan_stamps)
        keyframes = self.tracker.keyframes
        write_tum(staging / "trajectory.tum", stamps, self.optimized_poses)
        write_tum(staging / "odometry.tum", stamps, self.odometry_poses)
        write_tum(staging / "keyframes.tum", np.array([kf.stamp_ns for kf in keyframes]), self.graph.poses)
        if self.graph.map_to_prior is not None:
            from pipelines.build_gnss import write_geojson

            write_geojson(staging / "trajectory.geojson", self.priors, self.graph.map_to_prior, stamps,
                          self.optimized_poses)
        write_loops(staging / "loops.csv", self.loops)
        write_g2o(
            staging / "graph.g2o", self.graph.poses, self.keyframe_odometry, self.loops,
            self.config.graph, self.config.loops.verification, self.odometry_shapes,
        )
        write_degeneracy(staging / "degeneracy.csv", self.scan_indices, self.scan_stamps, self.scan_constraints)
        write_health(staging / "health.csv", self.scan_indices, self.scan_stamps, self.health.odometry)
        write_loop_details(staging / "loops_detail.json", self.loops, self.graph.loop_weights)
        (staging / "config.yaml").write_text(self.config.to_yaml())

    def _write_map_and_summary(self, staging: Path) -> None:
        from slam.mapping import write_ply

        write_ply(staging / "map.ply", self.map_points, self.map_intensity)
        from pipelines.build_gnss import gnss_summary
        from pipelines.export import Georeference, write_map_products  # grid, trunks.csv, exports: docs/export.md

        self.gnss_summary = gnss_summary(self.priors, self.graph.map_to_prior, self.map_points)
        georeference = self.gnss_summary.get("georeference")
        with self.timer("map_products"):
            write_map_products(staging, self.map_points, self.map_intensity, self.config,
                               georeference=Georeference.from_json(georeference) if georeference else None)
        with self.timer("database"):
            self._write_database(staging / "map.db")
        self.summary = self._summary()
        (staging / "summary.json").write_text(json.dumps(self.summary, indent=2) + "\n")

    # -- helpers ---------------------------------------------------------------------------
    def _write_database(self, path: Path) -> None:
        """``map.db`` for `map relocalize` / `map merge` (docs/database.md): the configured
        recognizer plus those of ``database.recognizers``."""
        from slam.database import database_from_keyframes, write_database

        database = database_from_keyframes(
            self.tracker.keyframes, self.graph.poses, self.loops, self.config, self.source.info,
            self.database_recognizers, scans=len(self.scan_poses), unsound_places=self.unsound_places,
        )
        write_database(path, database)

    # The report is derived from the other outputs: a failure in it must not throw away the
    # map (`map report OUT_DIR` can write it again).
    def _write_report(self, staging: Path) -> None:
        """report.html and its figures from the outputs written into ``staging``, or a warning."""
        from pipelines.report import write_report

        try:
            write_report(staging, ground_truth=self.ground_truth, ground_truth_path=self.ground_truth_path,
                         map_points=self.map_points)
        except Exception as exc:  # noqa: BLE001
            self._report_failed(exc)

    def _report_failed(self, exc: Exception) -> None:
        import sys

        print(f"warning: report.html not written ({type(exc).__name__}: {exc}); "
              f"run `map report {self.out_dir}`", file=sys.stderr)

    def _summary(self) -> dict:
        import slam
        from pipelines.build_outputs import degeneracy_summary

        info: SourceInfo = self.source.info
        final_correction = self.graph.poses[-1] @ np.linalg.inv(self.keyframe_odometry[-1])
        scans = len(self.scan_poses)
        summary = {
            "input": info.path,
            "input_kind": info.kind,
            "topic": info.topic,
            "fields": list(info.fields),
            "warnings": list(info.warnings),
            "scans": scans,
            "skipped_scans": self.skipped_scans,
            "keyframes": len(self.tracker.keyframes),
            "travel_m": round(self.tracker.travel, 3),
            "recognizer": self.recognizer.name,
            "layer_calibration": self.layer_calibration,
            "candidates": len(self.loops),
            "verified": sum(1 for e in self.loops if not np.isnan(e.fitness)),
            "accepted_loops": sum(1 for e in self.loops if e.accepted),
            "total_correction_m": round(float(np.linalg.norm(final_correction[:3, 3])), 4),
            "total_correction_deg": round(float(np.degrees(rotation_angle(final_correction))), 4),
            "graph": {
                "initial_error": self.graph.initial_error,
                "final_error": self.graph.final_error,
                "iterations": self.graph.iterations,
            },
            "degeneracy": degeneracy_summary(self.scan_constraints, self.config.odometry.degenerate_ratio),
            "health": self.health.summary(),
            "map_points": int(len(self.map_points)),
            "stage_seconds": {k: round(v, 3) for k, v in self.timer.seconds.items()},
            "wall_seconds": round(self.wall_time, 3),
            "scans_per_second": round(scans / self.wall_time, 3) if self.wall_time > 0 else None,
            "config_digest": self.config.digest(),
            "version": slam.__version__,
        }
        summary.update(self.gnss_summary)
        if self.too_few_points_note:
            summary["warnings"].append(self.too_few_points_note)
        summary["warnings"] += self.priors.warnings  # GNSS outliers, unused fixes, no floor seen
        if self.ground_truth is not None:
            from slam.evaluation import build_errors

            trajectories = {"odometry": self.odometry_poses, "optimized": self.optimized_poses}
            errors = build_errors(np.array(self.scan_stamps), trajectories, self.loops, self.ground_truth)
            summary["ground_truth"] = {**errors, "path": str(self.ground_truth_path)}
        return summary

    @contextmanager
    def _progress_bar(self):
        from pipelines.progress import progress_bar

        with progress_bar("map build", len(self.source), self.progress) as bar:
            yield bar.advance
