"""`map build`: a bag in, a corrected map, trajectories, loops and a summary out.

The steps run in a fixed order, each visible in ``BuildPipeline.run``:
read + odometry + keyframes + loop detection (one streaming pass over the scans), pose-graph
optimization, trajectory correction, writing the trajectories and loops, map assembly, writing
the map, map.db and the summary, and the report (``pipelines.report``).
"""

from __future__ import annotations

import csv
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

DEGENERACY_COLUMNS = (
    "scan_index", "stamp", "eig_min", "eig_max", "weak_x", "weak_y", "weak_z", "degenerate",
)
LOOP_COLUMNS = (
    "query_id", "match_id", "query_stamp", "match_stamp", "distance", "yaw",
    "fitness", "rmse", "accepted", "reason",
)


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
        self.scan_stamps: list[int] = []
        self.scan_indices: list[int] = []
        self.scan_poses: list[np.ndarray] = []
        self.skipped_scans = 0
        self.loops = []
        self.scan_constraints = []  # per scan: slam.odometry.degeneracy.ScanConstraint or None
        self.odometry_shapes: list[np.ndarray | None] = []  # per keyframe, see OdometryUncertainty

    # -- the steps, in order -------------------------------------------------------------
    def run(self) -> dict:
        from pipelines.output import staged_output_dir

        start = time.perf_counter()
        self._track()
        self._optimize()
        self._correct_trajectory()
        with staged_output_dir(self.out_dir, self.force) as staging:
            self._write_trajectories_and_loops(staging)
            self._assemble_map()
            self.wall_time = time.perf_counter() - start
            self._write_map_and_summary(staging)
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

        odometry = make_odometry(self.config)
        uncertainty = OdometryUncertainty(self.config.graph.max_odometry_inflation)
        self.tracker = KeyframeTracker(self.config.keyframes, self.config.mapping.voxel_size)
        detector = LoopDetector(self.config.loops, self.recognizer)
        # Described, a place is only needed for ICP verification and map.db, which both
        # voxelize it coarser: keeping every place at full resolution was most of a long
        # build's memory.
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
                    if step is None:
                        self.skipped_scans += 1
                        continue
                    self.scan_stamps.append(done.stamp_ns)
                    self.scan_indices.append(done.index)
                    self.scan_poses.append(step.pose)
                    self.scan_constraints.append(
                        None if step.information is None
                        else scan_constraint(step.information, step.pose, self.config.odometry.degenerate_ratio)
                    )
                    uncertainty.add(step.pose, step.information)
                    with self.timer("keyframes"):  # deskewing the scan included
                        keyframe = self.tracker.add_sweep(done.index, done.stamp_ns, step.pose, step.sweep)
                    if keyframe is None:
                        continue
                    self.odometry_shapes.append(uncertainty.take(keyframe.pose))
                    with self.timer("recognition"):
                        keyframe.descriptor = self.recognizer.describe(keyframe.place)
                        for name, recognizer in self.database_recognizers[1:]:
                            keyframe.stored_descriptors[name] = recognizer.describe(keyframe.place)
                    keyframe.place = keyframe.place.thinned(kept_place_voxel)
                    with self.timer("loops"):
                        self.loops.extend(detector.add(keyframe))
                if scan is None:
                    break
        with self.timer("keyframes"):
            self.tracker.finish()
        if not self.scan_poses:
            raise InputError(
                f"no scan in {self.source.info.path} has {self.config.input.min_points} or more valid points"
            )

    def _optimize(self) -> None:
        from slam.graph import optimize

        self.keyframe_odometry = np.stack([kf.pose for kf in self.tracker.keyframes])
        with self.timer("optimization"):
            self.graph = optimize(
                self.keyframe_odometry, self.loops, self.config.graph, self.config.loops.verification,
                self.odometry_shapes,
            )

    def _correct_trajectory(self) -> None:
        from slam.mapping import correct_scan_poses

        self.odometry_poses = np.stack(self.scan_poses)
        keyframe_stamps = np.array([kf.stamp_ns for kf in self.tracker.keyframes])
        with self.timer("mapping"):
            self.optimized_poses = correct_scan_poses(
                np.array(self.scan_stamps), self.odometry_poses, keyframe_stamps,
                self.keyframe_odometry, self.graph.poses,
            )

    def _assemble_map(self) -> None:
        from slam.mapping import assemble_map

        with self.timer("mapping"):
            self.map_points, self.map_intensity = assemble_map(
                self.tracker.segments, self.graph.poses, self.config.mapping.voxel_size
            )
        # The segments are in the map now; the outputs still to write (map.db, the report)
        # need the places only, and the segments are the largest thing the build holds.
        self.tracker.segments.clear()

    def _write_trajectories_and_loops(self, staging: Path) -> None:
        """The outputs known once the graph is optimized: all the report reads but the map
        and the summary."""
        from slam.graph import write_g2o
        from slam.trajectory import write_tum

        stamps = np.array(self.scan_stamps)
        keyframes = self.tracker.keyframes
        write_tum(staging / "trajectory.tum", stamps, self.optimized_poses)
        write_tum(staging / "odometry.tum", stamps, self.odometry_poses)
        write_tum(staging / "keyframes.tum", np.array([kf.stamp_ns for kf in keyframes]), self.graph.poses)
        self._write_loops(staging / "loops.csv")
        write_g2o(
            staging / "graph.g2o", self.graph.poses, self.keyframe_odometry, self.loops,
            self.config.graph, self.config.loops.verification, self.odometry_shapes,
        )
        self._write_degeneracy(staging / "degeneracy.csv")
        self._write_loop_details(staging / "loops_detail.json")
        (staging / "config.yaml").write_text(self.config.to_yaml())

    def _write_map_and_summary(self, staging: Path) -> None:
        from slam.mapping import write_ply

        write_ply(staging / "map.ply", self.map_points, self.map_intensity)
        from pipelines.export import write_map_products  # grid, trunks.csv, exports: docs/export.md

        with self.timer("map_products"):
            write_map_products(staging, self.map_points, self.map_intensity, self.config)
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
            self.database_recognizers, scans=len(self.scan_poses),
        )
        write_database(path, database)

    def _write_degeneracy(self, path: Path) -> None:
        """Per scan, how well its registration constrained translation (GICP backend only)."""
        if not any(c is not None for c in self.scan_constraints):
            return
        with open(path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(DEGENERACY_COLUMNS)
            for index, stamp, constraint in zip(self.scan_indices, self.scan_stamps, self.scan_constraints):
                if constraint is None:
                    continue
                writer.writerow([
                    index, f"{stamp * 1e-9:.9f}", f"{constraint.eigenvalues[0]:.6g}",
                    f"{constraint.eigenvalues[2]:.6g}", *(f"{v:.4f}" for v in constraint.weak_direction),
                    int(constraint.degenerate),
                ])

    def _degeneracy_summary(self) -> dict | None:
        constraints = [c for c in self.scan_constraints if c is not None]
        if not constraints:
            return None
        ratios = np.array([c.ratio for c in constraints])
        return {
            "scans_analysed": len(constraints),
            "degenerate_scans": int(sum(c.degenerate for c in constraints)),
            "degenerate_share": round(float(np.mean([c.degenerate for c in constraints])), 4),
            "median_ratio": round(float(np.median(ratios)), 5),
            "threshold_ratio": self.config.odometry.degenerate_ratio,
        }

    def _write_loops(self, path: Path) -> None:
        with open(path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(LOOP_COLUMNS)
            for edge in self.loops:
                writer.writerow([
                    edge.query_id, edge.match_id, f"{edge.query_stamp_ns * 1e-9:.9f}",
                    f"{edge.match_stamp_ns * 1e-9:.9f}", f"{edge.distance:.5f}",
                    "" if edge.yaw is None else f"{edge.yaw:.5f}",
                    "" if np.isnan(edge.fitness) else f"{edge.fitness:.4f}",
                    "" if np.isnan(edge.rmse) else f"{edge.rmse:.4f}",
                    int(edge.accepted), edge.reason,
                ])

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

    def _write_loop_details(self, path: Path) -> None:
        """What the report needs beyond loops.csv, row for row: the measured relative pose of
        each verified candidate (match <- query, TUM order ``x y z qx qy qz qw``) and the
        graph's weight of each accepted loop (GNC: near 0 = overruled by the graph)."""
        from slam.trajectory import poses_to_tum_rows

        weights = iter(self.graph.loop_weights)
        rows = []
        for edge in self.loops:
            measured = None
            if not np.isnan(edge.fitness):
                measured = [round(float(v), 9) for v in poses_to_tum_rows([0], edge.transform[None])[0, 1:]]
            weight = next(weights, 1.0) if edge.accepted else None
            rows.append({"query_id": edge.query_id, "match_id": edge.match_id, "measured": measured, "graph_weight": weight})
        path.write_text(json.dumps({"format": "loopmap-loops-detail-1", "loops": rows}) + "\n")

    def _summary(self) -> dict:
        import slam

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
            "degeneracy": self._degeneracy_summary(),
            "map_points": int(len(self.map_points)),
            "stage_seconds": {k: round(v, 3) for k, v in self.timer.seconds.items()},
            "wall_seconds": round(self.wall_time, 3),
            "scans_per_second": round(scans / self.wall_time, 3) if self.wall_time > 0 else None,
            "config_digest": self.config.digest(),
            "version": slam.__version__,
        }
        if self.ground_truth is not None:
            summary["ground_truth"] = self._ground_truth_errors()
        return summary

    def _ground_truth_errors(self) -> dict:
        from slam.evaluation import absolute_trajectory_error

        stamps = np.array(self.scan_stamps)
        result = {}
        for name, poses in (("odometry", self.odometry_poses), ("optimized", self.optimized_poses)):
            error = absolute_trajectory_error((stamps, poses), self.ground_truth)
            result[f"{name}_ate_rmse_m"] = round(error.rmse, 4)
            result[f"{name}_ate_max_m"] = round(error.max, 4)
        result["false_loops"] = self._false_loops()
        result["path"] = str(self.ground_truth_path)
        return result

    def _false_loops(self, threshold_m: float = 3.0) -> int:
        """Accepted loops whose two keyframes are more than ``threshold_m`` apart in truth."""
        from slam.geometry import interpolate_poses

        gt_stamps, gt_poses = self.ground_truth
        origin = gt_stamps[0]
        count = 0
        for edge in self.loops:
            if not edge.accepted:
                continue
            a, b = interpolate_poses(
                (gt_stamps - origin) * 1e-9, gt_poses,
                (np.array([edge.query_stamp_ns, edge.match_stamp_ns]) - origin) * 1e-9,
            )
            count += int(np.linalg.norm(a[:3, 3] - b[:3, 3]) > threshold_m)
        return count

    @contextmanager
    def _progress_bar(self):
        from pipelines.progress import progress_bar

        with progress_bar("map build", len(self.source), self.progress) as bar:
            yield bar.advance
