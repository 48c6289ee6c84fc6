"""`map relocalize`: localize every scan of a query bag in a saved map (``map.db``).

Outputs (one staged folder, renamed into place at the end):

==========================  ===================================================================
``relocalized.tum``         map-frame pose of every localized scan (header stamps)
``odometry.tum``            the query's own odometry (its first scan's frame), every scan
``relocalization.csv``      per scan: status, the map keyframe checked, fitness, event, time
``summary.json``            share localized, first fix, locks/losses, time per scan; with
                            ``--gt``: errors and the share within 0.5 m / 2 deg
``report.html`` + PNGs      the query path over the map, status and errors along the query
==========================  ===================================================================

Scans before the first fix, and scans while lost, count as not localized.
"""

from __future__ import annotations

import csv
import json
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from slam.errors import InputError

CSV_COLUMNS = (
    "scan", "stamp", "status", "keyframe", "fitness", "structure_fitness", "rmse", "event",
    "time_ms", "error_m", "error_deg",
)
# A localized scan counts as right within these of the truth, and as wrong beyond WRONG_M.
ACCURATE_M, ACCURATE_DEG, WRONG_M = 0.5, 2.0, 2.0


def default_output_dir(query_path: Path) -> Path:
    query_path = Path(query_path).absolute()
    stem = query_path.stem if query_path.is_file() else query_path.name
    return query_path.parent / f"{stem}_relocalized"


def read_reference(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A reference trajectory: a TUM file, or a `map simulate` folder (its ground truth moved
    into the simulated world frame, which all sessions of one world share)."""
    from slam.trajectory import read_tum

    path = Path(path)
    if path.is_dir():
        world_file, truth_file = path / "world.json", path / "ground_truth.tum"
        if not (world_file.is_file() and truth_file.is_file()):
            raise InputError(f"{path} is neither a TUM file nor a `map simulate` folder")
        first = np.array(json.loads(world_file.read_text())["first_scan_world_pose"], dtype=np.float64)
        stamps, poses = read_tum(truth_file)
        return stamps, first @ poses
    return read_tum(path)


def truth_in_map(database, query_reference, map_reference=None):
    """The query's reference poses in the map frame, and how they were put there.

    With ``map_reference`` (the mapping session's reference, in the same frame as the
    query's): aligned on the map keyframes (``slam.relocalization.map_alignment``); without
    it the query reference is taken to be in the map frame already.
    """
    from slam.relocalization import map_alignment

    stamps, poses = query_reference
    if map_reference is None:
        return (stamps, poses), "query reference taken as map frame"
    try:
        alignment = map_alignment(database, map_reference)
    except ValueError as exc:
        raise InputError(f"--map-gt: {exc}") from None
    return (stamps, np.linalg.inv(alignment) @ poses), "aligned on the map keyframes"


class RelocalizePipeline:
    def __init__(
        self,
        database_path: Path,
        query_path: Path,
        out_dir: Path,
        recognizer: str | None = None,
        config=None,
        relocalization: dict | None = None,
        topic: str | None = None,
        ground_truth: Path | None = None,
        map_ground_truth: Path | None = None,
        force: bool = False,
        progress: bool = True,
        report: bool = True,
        scan_range: tuple[int | None, int | None, int | None] | tuple[int | None, int | None] | None = None,
    ) -> None:
        from pipelines.output import check_output_dir
        from slam.config import with_section
        from slam.database import open_database
        from slam.io import open_source

        self.out_dir = Path(out_dir)
        self.force, self.progress, self.report = force, progress, report
        check_output_dir(self.out_dir, force)
        self.database_path = Path(database_path)
        self.database = open_database(database_path)
        # The map's own configuration (query places must be built like the map's places),
        # with the relocalization section of this run: ``relocalization`` overrides, or the
        # defaults derived from the map's config.
        if config is None:
            self.database.loop_config()  # a stored config that no longer validates: one clear line
            config = with_section(self.database.config, "relocalization", relocalization or {})
        self.config = config
        if map_ground_truth is not None and ground_truth is None:
            raise InputError("--map-gt needs --gt (the query's reference in the same frame)")
        self.truth, self.truth_note = None, None
        if ground_truth is not None:
            query_reference = read_reference(ground_truth)
            map_reference = read_reference(map_ground_truth) if map_ground_truth is not None else None
            self.truth, self.truth_note = truth_in_map(self.database, query_reference, map_reference)
        self.source = open_source(query_path, topic=topic or self.config.input.topic, scan_range=scan_range)
        from descriptors import from_state
        from slam.relocalization import ScanRelocalizer

        self.relocalizer = ScanRelocalizer(self.database, self.config, recognizer, restore=from_state)
        self.results = []

    def run(self) -> dict:
        start = time.perf_counter()
        with self._progress_bar() as advance:
            for scan in self.source:
                advance()
                self.results += self.relocalizer.add(scan)
            self.results += self.relocalizer.finish()
        if not self.results:
            raise InputError(f"no scan in {self.source.info.path} has {self.config.input.min_points} or more valid points")
        self.wall_time = time.perf_counter() - start
        self.errors = self._errors()
        self._write_outputs()
        return self.summary

    # -- evaluation ----------------------------------------------------------------------------
    def _errors(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Per scan (translation m, rotation deg) against the truth; NaN where not localized
        or without a reference pose at that stamp."""
        if self.truth is None:
            return None
        from slam.evaluation import associate
        from slam.relocalization import pose_errors

        translation = np.full(len(self.results), np.nan)
        rotation = np.full(len(self.results), np.nan)
        localized = [i for i, r in enumerate(self.results) if r.pose is not None]
        if not localized:
            return translation, rotation
        stamps = np.array([self.results[i].stamp_ns for i in localized])
        est, ref = associate(stamps, self.truth[0])
        rows = np.array(localized)[est]
        t, a = pose_errors(np.stack([self.results[i].pose for i in rows]), self.truth[1][ref])
        translation[rows], rotation[rows] = t, a
        return translation, rotation

    def _summary(self) -> dict:
        results = self.results
        localized = np.array([r.pose is not None for r in results])
        seconds = np.array([r.seconds for r in results])
        cpu = np.array([r.cpu_seconds for r in results])
        events = [r.event for r in results]
        first = int(np.argmax(localized)) if localized.any() else None
        summary = {
            "database": str(self.database_path.absolute()),
            "database_sha256": self.database.digest,
            "query": self.source.info.path,
            "recognizer": self.relocalizer.localizer.recognizer_name,
            "scans": len(results),
            "localized_scans": int(localized.sum()),
            "share_localized": round(float(localized.mean()), 4),
            "first_fix_scan": None if first is None else results[first].index,
            "first_fix_after_s": None if first is None else round((results[first].stamp_ns - results[0].stamp_ns) * 1e-9, 3),
            "locks": sum(e.startswith("locked") for e in events),
            "losses": sum(e.startswith("lost") for e in events),
            "global_searches": sum(e.startswith(("search", "fix", "locked")) for e in events),
            "checks": sum(e.startswith(("checked", "check failed", "lost")) for e in events),
            "failed_checks": sum(e.startswith(("check failed", "lost")) for e in events),
            "ms_per_scan": {
                "mean": round(1e3 * float(seconds.mean()), 2),
                "median": round(1e3 * float(np.median(seconds)), 2),
                "p95": round(1e3 * float(np.percentile(seconds, 95)), 2),
                "max": round(1e3 * float(seconds.max()), 2),
                "cpu_mean": round(1e3 * float(cpu.mean()), 2),
            },
            "stage_ms_per_scan": {
                stage: round(1e3 * float(np.mean([r.stage_seconds.get(stage, 0.0) for r in results])), 2)
                for stage in ("odometry", "places", "localization")
            },
            "stage_cpu_ms_per_scan": {
                stage: round(1e3 * float(np.mean([r.stage_cpu_seconds.get(stage, 0.0) for r in results])), 2)
                for stage in ("odometry", "places", "localization")
            },
            "wall_seconds": round(self.wall_time, 3),
            "warnings": list(self.source.info.warnings),
        }
        too_few = self.relocalizer.odometry.too_few_points_note()
        if too_few:
            summary["warnings"].append(too_few)
        if self.errors is not None:
            translation, rotation = self.errors
            known = np.isfinite(translation)
            right = known & (translation <= ACCURATE_M) & (rotation <= ACCURATE_DEG)
            summary["ground_truth"] = {
                "alignment": self.truth_note,
                "share_within_0.5m_2deg": round(float(right.sum()) / len(results), 4),
                "localized_with_truth": int(known.sum()),
                "wrong_over_2m": int((translation[known] > WRONG_M).sum()),
                "error_median_m": round(float(np.median(translation[known])), 4) if known.any() else None,
                "error_max_m": round(float(translation[known].max()), 4) if known.any() else None,
                "error_max_deg": round(float(rotation[known].max()), 3) if known.any() else None,
            }
        return summary

    # -- outputs ---------------------------------------------------------------------------
    def _write_outputs(self) -> None:
        from pipelines.output import staged_output_dir
        from slam.trajectory import write_tum

        localized = [r for r in self.results if r.pose is not None]
        with staged_output_dir(self.out_dir, self.force) as staging:
            write_tum(
                staging / "relocalized.tum", np.array([r.stamp_ns for r in localized], dtype=np.int64),
                np.stack([r.pose for r in localized]) if localized else np.empty((0, 4, 4)),
            )
            write_tum(
                staging / "odometry.tum", np.array([r.stamp_ns for r in self.results], dtype=np.int64),
                np.stack([r.odometry_pose for r in self.results]),
            )
            self._write_csv(staging / "relocalization.csv")
            self.summary = self._summary()
            (staging / "summary.json").write_text(json.dumps(self.summary, indent=2) + "\n")
            if self.report:
                from pipelines.relocalize_report import write_relocalization_report

                write_relocalization_report(
                    staging, self.database, self.results, self.summary, self.errors, self.database_path
                )

    def _write_csv(self, path: Path) -> None:
        translation, rotation = self.errors if self.errors is not None else (None, None)
        with open(path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(CSV_COLUMNS)
            for i, r in enumerate(self.results):
                m = r.match
                writer.writerow([
                    r.index, f"{r.stamp_ns // 10**9}.{r.stamp_ns % 10**9:09d}", r.status,
                    "" if m is None else m.row,
                    "" if m is None else f"{m.fitness:.4f}",
                    "" if m is None else f"{m.structure_fitness:.4f}",
                    "" if m is None else f"{m.rmse:.4f}",
                    r.event, f"{1e3 * r.seconds:.2f}",
                    "" if translation is None or not np.isfinite(translation[i]) else f"{translation[i]:.4f}",
                    "" if rotation is None or not np.isfinite(rotation[i]) else f"{rotation[i]:.3f}",
                ])

    @contextmanager
    def _progress_bar(self):
        from pipelines.progress import progress_bar

        with progress_bar("map relocalize", len(self.source), self.progress) as bar:
            yield bar.advance
