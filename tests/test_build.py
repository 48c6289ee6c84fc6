"""`map build` end to end on real bags and on a simulated orchard, through the CLI."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import REAL_DATA, ahead, run_map

from slam.evaluation import absolute_trajectory_error
from slam.trajectory import read_tum

OUTPUTS = (
    "map.ply", "trajectory.tum", "odometry.tum", "keyframes.tum", "loops.csv",
    "graph.g2o", "config.yaml", "summary.json",
)
LOOP_HEADER = "query_id,match_id,query_stamp,match_stamp,distance,yaw,fitness,rmse,accepted,reason"


def _loops(out: Path) -> list[dict]:
    with open(out / "loops.csv") as f:
        return list(csv.DictReader(f))


# balm_build and orchard_build are session fixtures in conftest.py (the report tests share them).


@pytest.mark.slow
def test_balm_outputs_are_complete(balm_build: Path) -> None:
    for name in OUTPUTS:
        assert (balm_build / name).stat().st_size > 0, name
    assert (balm_build / "loops.csv").read_text().splitlines()[0] == LOOP_HEADER
    summary = json.loads((balm_build / "summary.json").read_text())
    assert summary["scans"] == 177
    assert summary["keyframes"] > 20
    assert set(summary["stage_seconds"]) >= {"odometry", "keyframes", "loops", "optimization", "mapping"}
    stamps, poses = read_tum(balm_build / "trajectory.tum")
    assert len(stamps) == 177 and np.allclose(poses[0], np.eye(4), atol=1e-6)
    import open3d as o3d

    cloud = o3d.t.io.read_point_cloud(str(balm_build / "map.ply"))
    assert len(cloud.point.positions) == summary["map_points"] > 10_000
    assert "intensity" in cloud.point


@pytest.mark.slow
def test_balm_closes_the_revisit(balm_build: Path, real_data: Path) -> None:
    """Scans ~114 and ~176 are 2.2 m apart: the end of the walk must be tied back to it."""
    reference = read_tum(real_data / "balm_ouster" / "reference_lio_tum.txt")
    scan_stamps = reference[0] * 1e-9
    accepted = [row for row in _loops(balm_build) if row["accepted"] == "1"]
    assert accepted, "no loop accepted"
    revisit = [
        row for row in accepted
        if float(row["query_stamp"]) >= scan_stamps[160] and scan_stamps[100] <= float(row["match_stamp"]) <= scan_stamps[125]
    ]
    assert revisit, f"no accepted loop at the revisit: {accepted}"


@pytest.mark.slow
def test_balm_trajectory_matches_the_reference(balm_build: Path, real_data: Path) -> None:
    # The reference is the authors' lidar-inertial odometry; consecutive poses agree to
    # 5-8 cm, so 0.25 m RMSE (measured: 0.06 m) is far below any tracking failure
    # (KISS-ICP with its defaults ends at 6.8 m on this bag).
    reference = read_tum(real_data / "balm_ouster" / "reference_lio_tum.txt")
    optimized = absolute_trajectory_error(read_tum(balm_build / "trajectory.tum"), reference)
    odometry = absolute_trajectory_error(read_tum(balm_build / "odometry.tum"), reference)
    assert optimized.rmse < 0.25
    assert optimized.rmse <= odometry.rmse + 0.02


@ahead()
def hku_build(folder: Path) -> Path:
    """`map build` of the real HKU Livox bag (default config)."""
    result = run_map("build", str(REAL_DATA / "hku_mb_livox" / "bag"), "--out", str(folder / "hku"), "--quiet")
    assert result.returncode == 0, result.stderr
    return folder / "hku"


@pytest.mark.slow
def test_hku_livox_lands_near_the_optimized_reference(real_data: Path, hku_build: Path) -> None:
    out = hku_build
    reference = read_tum(real_data / "hku_mb_livox" / "optimized_poses_tum.txt")
    error = absolute_trajectory_error(read_tum(out / "trajectory.tum"), reference)
    assert error.rmse < 0.5  # KISS-ICP alone: 1.5 m; measured here: 0.09 m
    summary = json.loads((out / "summary.json").read_text())
    # The walk turns back on itself within a place length (10 m): those revisits share scans
    # with the query's place and are not loops (loops.exclude_recent); no loop the graph still
    # disagrees with may be accepted.
    assert summary["candidates"] >= 1
    assert summary["health"]["map_status"] in ("corrected", "odometry only")


@pytest.mark.slow
def test_orchard_build_accepts_no_false_loop_and_never_worsens_odometry(orchard_build) -> None:
    sim, out = orchard_build
    summary = json.loads((out / "summary.json").read_text())
    gt = summary["ground_truth"]
    assert gt["false_loops"] == 0
    assert gt["optimized_ate_rmse_m"] <= gt["odometry_ate_rmse_m"] + 0.02
    assert gt["optimized_ate_rmse_m"] < 0.5
    # Every accepted loop joins places within 3 m in ground truth.
    truth = read_tum(sim / "ground_truth.tum")
    for row in _loops(out):
        if row["accepted"] != "1":
            continue
        ids = np.searchsorted(truth[0], [float(row["query_stamp"]) * 1e9 - 1e3, float(row["match_stamp"]) * 1e9 - 1e3])
        a, b = truth[1][ids[0], :3, 3], truth[1][ids[1], :3, 3]
        assert np.linalg.norm(a - b) <= 3.0


# -- bad input: one line on stderr, exit code 2, nothing written --------------------------

def _assert_clean_failure(result: subprocess.CompletedProcess, *fragments: str) -> None:
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0]


def test_missing_path(tmp_path: Path) -> None:
    out = tmp_path / "out"
    _assert_clean_failure(run_map("build", str(tmp_path / "nope.mcap"), "--out", str(out)), "nope.mcap")
    assert not out.exists()


def test_unknown_format(tmp_path: Path) -> None:
    bogus = tmp_path / "scan.txt"
    bogus.write_text("not a bag\n")
    _assert_clean_failure(run_map("build", str(bogus), "--out", str(tmp_path / "out")))
    assert not (tmp_path / "out").exists()


def test_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    _assert_clean_failure(run_map("build", str(tmp_path / "empty"), "--out", str(tmp_path / "out")))


def test_unknown_config_names_the_choices(real_data: Path, tmp_path: Path) -> None:
    result = run_map("build", str(real_data / "balm_ouster" / "bag"), "--config", "nosuch", "--out", str(tmp_path / "o"))
    _assert_clean_failure(result, "nosuch", "orchard")


def test_invalid_config_value_names_the_key(real_data: Path, tmp_path: Path) -> None:
    config = tmp_path / "bad.yaml"
    config.write_text("loops:\n  verification:\n    min_fitness: 2.0\n")
    result = run_map("build", str(real_data / "balm_ouster" / "bag"), "--config", str(config), "--out", str(tmp_path / "o"))
    _assert_clean_failure(result, "loops.verification.min_fitness")


def test_existing_output_is_kept_without_force(real_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    result = run_map("build", str(real_data / "balm_ouster" / "bag"), "--out", str(out))
    _assert_clean_failure(result, "--force")
    assert [p.name for p in out.iterdir()] == ["precious.txt"]


def test_dump_config_resolves_derived_values() -> None:
    result = run_map("dump-config", "orchard")
    assert result.returncode == 0, result.stderr
    import yaml

    config = yaml.safe_load(result.stdout)
    assert config["odometry"]["voxel_size"] > 0
    assert config["loops"]["exclude_recent"] == config["keyframes"]["place_length"]


def test_the_build_maps_the_scans_make_odometry_registers(real_data: Path, tmp_path: Path) -> None:
    """`map build` runs ``make_odometry(config)``, the odometry `map relocalize` runs: its
    poses, scan for scan, and the scans it skips (too few points) counted, not mapped."""
    from pipelines.build import BuildPipeline
    from slam.config import load_config
    from slam.io import open_source
    from slam.odometry import make_odometry

    bag = real_data / "balm_ouster" / "bag"
    counts = sorted(len(scan.points) for scan in open_source(bag, scan_range=(0, 30)))
    config = load_config("default", {"input": {"min_points": counts[3]}})  # three scans have fewer
    odometry = make_odometry(config)
    expected = [step for scan in open_source(bag, scan_range=(0, 30)) for _, step in odometry.add(scan)]
    expected += [step for _, step in odometry.finish()]
    summary = BuildPipeline(bag, config, tmp_path / "out", progress=False, report=False, scan_range=(0, 30)).run()
    assert summary["skipped_scans"] == sum(step is None for step in expected) == 3
    _, poses = read_tum(tmp_path / "out" / "odometry.tum")
    # TUM rows are written to 9 decimals
    assert np.allclose(poses, np.stack([step.pose for step in expected if step is not None]), atol=1e-6)
    assert set(summary["stage_seconds"]) >= {"read", "odometry", "keyframes"}


def test_a_failing_recognizer_stops_the_build_and_writes_nothing(real_data: Path, tmp_path: Path) -> None:
    import pytest

    from pipelines.build import BuildPipeline
    from slam.config import load_config

    pipeline = BuildPipeline(
        real_data / "balm_ouster" / "bag", load_config("default"), tmp_path / "out",
        progress=False, report=False, scan_range=(0, 40),
    )

    def broken(place):
        raise RuntimeError("descriptor failed")

    pipeline.recognizer.describe = broken
    with pytest.raises(RuntimeError, match="descriptor failed"):
        pipeline.run()
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    # The staging folder went, and with it the segments and places it held (slam.cloud_files).
    assert not list(tmp_path.glob(".out.tmp-*"))


_KILLED_WHILE_WRITING = """
import os, signal, sys
from pathlib import Path
from pipelines.build import BuildPipeline
from slam.config import load_config

class KilledWhileWriting(BuildPipeline):
    def _write_map_and_summary(self, staging):
        super()._write_map_and_summary(staging)  # the map, map.db and the summary written
        os.kill(os.getpid(), signal.SIGKILL)  # as the out-of-memory killer would

KilledWhileWriting(
    Path(sys.argv[1]), load_config("default"), Path(sys.argv[2]), force=True, progress=False, scan_range=(0, 40)
).run()
"""


def test_a_build_killed_while_writing_leaves_the_previous_output_whole(real_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    killed = subprocess.run(
        [sys.executable, "-c", _KILLED_WHILE_WRITING, str(real_data / "balm_ouster" / "bag"), str(out)],
        capture_output=True, text=True, timeout=600,
    )
    assert killed.returncode == -9, killed.stderr
    assert [p.name for p in out.iterdir()] == ["precious.txt"]
    assert (out / "precious.txt").read_text() == "keep me"


def test_the_segments_and_places_wait_on_disk_in_the_staging_folder(rows_sim: Path, tmp_path: Path, monkeypatch) -> None:
    """`map build` keeps each keyframe's map segment and place in its staging folder (.npy
    files) from when they are made until the map and map.db are written: what is read back
    is bit for bit what was made, so the map and map.db's places are the ones the clouds held
    in memory make; the files are gone from the output."""
    from pipelines.build import BuildPipeline
    from slam import cloud_files
    from slam.config import load_config
    from slam.database import open_database, quantize_places
    from slam.mapping import assemble_map

    segments, places = [], []  # each cloud as the build made it, kept in memory here only

    class RememberedSegments(cloud_files.SegmentFiles):
        def append(self, segment) -> None:
            segments.append(segment)
            super().append(segment)

    class RememberedPlace(cloud_files.StoredPlace):
        def __init__(self, place, files, number) -> None:
            places.append(place)
            super().__init__(place, files, number)

    monkeypatch.setattr(cloud_files, "SegmentFiles", RememberedSegments)
    monkeypatch.setattr(cloud_files, "StoredPlace", RememberedPlace)
    seen: dict = {}

    class Build(BuildPipeline):
        def _assemble_map(self) -> None:
            for name, folder in (("segments", self.tracker.segments.folder), ("places", self.place_files.folder)):
                seen[name] = folder.parent.name, folder.name, sorted(p.name for p in folder.iterdir())
            seen["segments read back"] = list(self.tracker.segments)
            seen["places read back"] = [(kf.place.points, kf.place.intensity) for kf in self.tracker.keyframes]
            super()._assemble_map()

    config = load_config("default")
    out = tmp_path / "out"
    pipeline = Build(rows_sim / "bag", config, out, progress=False, report=False, scan_range=(0, 60))
    summary = pipeline.run()
    assert summary["keyframes"] == len(segments) == len(places) >= 3
    files = sorted([f"{i}.points.npy" for i in range(len(places))] + [f"{i}.intensity.npy" for i in range(len(places))])
    assert seen["segments"][0].startswith(".out.tmp-") and seen["segments"][1:] == (".segments", files)
    assert seen["places"][0] == seen["segments"][0] and seen["places"][1:] == (".places", files)
    for kept, read in zip(segments, seen["segments read back"], strict=True):
        assert read.keyframe_id == kept.keyframe_id
        assert read.points.dtype == kept.points.dtype == np.float32 and np.array_equal(read.points, kept.points)
        assert read.intensity.dtype == np.float32 and np.array_equal(read.intensity, kept.intensity)
    for kept, (points, intensity) in zip(places, seen["places read back"], strict=True):
        assert points.dtype == kept.points.dtype == np.float32 and np.array_equal(points, kept.points)
        assert intensity.dtype == np.float32 and np.array_equal(intensity, kept.intensity)
    map_points, map_intensity = assemble_map(segments, pipeline.graph.poses, config.mapping.voxel_size)
    assert np.array_equal(pipeline.map_points, map_points) and np.array_equal(pipeline.map_intensity, map_intensity)
    database = open_database(out / "map.db")
    place_points, offsets, quantum, place_intensity = quantize_places(places, database.place_voxel_size)
    assert np.array_equal(database.place_points, place_points) and np.array_equal(database.place_offsets, offsets)
    assert database.place_quantum == quantum and np.array_equal(database.place_intensity, place_intensity)
    assert not (out / ".segments").exists() and not (out / ".places").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging folder left beside it
