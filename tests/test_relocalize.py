"""`map relocalize` and `map merge` on simulated orchards with exact ground truth.

The map is the shared summer orchard build (``orchard_build``: seed 3, 2 rows x 16 m, two
cruises). Queries: the same block in spring, driven backwards 0.2 m to the side at another
speed; and a spring orchard of another layout seed (same size, other trees), where nothing
may be localized.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import ahead, run_map, simulate

from pipelines.relocalize import read_reference
from slam.database import open_database
from slam.relocalization import map_alignment, pose_errors
from slam.trajectory import read_tum


def _simulate(root: Path, **options) -> Path:
    return simulate(root, "orchard", rows=2, row_length=16.0, **options)


@ahead()
def spring_query(folder: Path) -> Path:
    return _simulate(folder / "sim", season="spring", seed=3, cruises=1, max_speed=1.6, reverse=True,
                     route_offset=(0.2, 0.0))


@ahead("orchard_build", "spring_query")
def spring_relocalized(folder: Path, orchard_build: tuple[Path, Path], spring_query: Path) -> Path:
    map_sim, build = orchard_build
    out = folder / "out"
    result = run_map(
        "relocalize", str(build / "map.db"), str(spring_query / "bag"), "--out", str(out),
        "--gt", str(spring_query), "--map-gt", str(map_sim), "--quiet",
    )
    assert result.returncode == 0, result.stderr
    return out


@ahead("orchard_build")
def other_relocalized(folder: Path, orchard_build: tuple[Path, Path]) -> Path:
    """A spring orchard of another layout seed (same size, other trees) relocalized in the map."""
    other = _simulate(folder / "other", season="spring", seed=11, cruises=1, max_speed=1.6, scans=150)
    out = folder / "out"
    _, build = orchard_build
    result = run_map("relocalize", str(build / "map.db"), str(other / "bag"), "--out", str(out), "--quiet", "--no-report")
    assert result.returncode == 0, result.stderr
    return out


@ahead("orchard_build", "spring_query")
def spring_merged(folder: Path, orchard_build: tuple[Path, Path], spring_query: Path) -> Path:
    """`map merge` of the map's database and the spring bag."""
    _, build = orchard_build
    merged = folder / "merged.db"
    result = run_map("merge", str(build / "map.db"), str(spring_query / "bag"), "--out", str(merged), "--quiet")
    assert result.returncode == 0, result.stderr
    return merged


@pytest.mark.slow
def test_spring_queries_localize_in_the_summer_map(spring_relocalized: Path, spring_query: Path) -> None:
    summary = json.loads((spring_relocalized / "summary.json").read_text())
    scans = json.loads((spring_query / "world.json").read_text())["scans"]
    assert summary["scans"] == scans
    truth = summary["ground_truth"]
    # Every query scan counts, those before the first fix as not localized.
    assert truth["share_within_0.5m_2deg"] >= 0.95, summary
    assert truth["wrong_over_2m"] == 0
    assert summary["first_fix_scan"] <= 10
    with open(spring_relocalized / "relocalization.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == scans
    assert {row["status"] for row in rows} <= {"localized", "lost"}
    localized = [row for row in rows if row["status"] == "localized"]
    assert len(localized) == summary["localized_scans"]
    assert max(float(row["error_m"]) for row in localized) < 0.5
    stamps, poses = read_tum(spring_relocalized / "relocalized.tum")
    assert len(stamps) == len(localized)
    for name in ("odometry.tum", "report.html", "report_map.png", "report_timeline.png"):
        assert (spring_relocalized / name).stat().st_size > 0, name


@pytest.mark.slow
def test_relocalized_poses_match_the_truth_without_the_tool_s_own_scoring(
    spring_relocalized: Path, spring_query: Path, orchard_build: tuple[Path, Path]
) -> None:
    """Recompute the errors from relocalized.tum and the simulator's world poses, with the
    map frame taken by definition (the map's first scan), not fitted: the map's own
    anchoring error (~1 degree) comes on top, so the bound is looser."""
    from slam.evaluation import associate

    map_sim, build = orchard_build
    database = open_database(build / "map.db")
    map_world = read_reference(map_sim)
    query_world = read_reference(spring_query)
    first_scan = map_world[1][0] @ np.linalg.inv(database.poses[0])
    stamps, poses = read_tum(spring_relocalized / "relocalized.tum")
    est, ref = associate(stamps, query_world[0])
    translation, rotation = pose_errors(poses[est], np.linalg.inv(first_scan) @ query_world[1][ref])
    assert len(est) == len(stamps) and translation.max() < 1.0 and rotation.max() < 3.0
    fitted = np.linalg.inv(map_alignment(database, map_world)) @ query_world[1][ref]
    assert np.median(pose_errors(poses[est], fitted)[0]) < 0.1


@pytest.mark.slow
def test_a_different_orchard_localizes_nothing(other_relocalized: Path) -> None:
    out = other_relocalized
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scans"] == 150 and summary["localized_scans"] == 0, summary
    assert summary["global_searches"] > 10
    assert read_tum_or_empty(out / "relocalized.tum") == 0


def read_tum_or_empty(path: Path) -> int:
    lines = [line for line in path.read_text().splitlines() if line and not line.startswith("#")]
    return len(lines)


@pytest.mark.slow
def test_merge_puts_the_second_session_in_the_first_frame(
    orchard_build: tuple[Path, Path], spring_query: Path, spring_merged: Path
) -> None:
    from slam.evaluation import associate

    map_sim, build = orchard_build
    merged_path = spring_merged
    first = open_database(build / "map.db")
    merged = open_database(merged_path)
    assert len(merged.session_info) == 2 and set(np.unique(merged.sessions)) == {0, 1}
    assert len(merged) > len(first) and np.count_nonzero(merged.sessions == 0) == len(first)
    inter = [pair for pair in merged.loops if merged.sessions[pair[0]] != merged.sessions[pair[1]]]
    assert len(inter) >= 10
    # The second session's keyframes, against its truth moved into the first map's frame.
    to_map = np.linalg.inv(map_alignment(first, read_reference(map_sim)))
    query_world = read_reference(spring_query)
    rows = np.nonzero(merged.sessions == 1)[0]
    est, ref = associate(merged.stamps_ns[rows], query_world[0])
    translation, rotation = pose_errors(merged.poses[rows[est]], to_map @ query_world[1][ref])
    assert len(est) == len(rows)
    assert translation.max() < 0.3 and rotation.max() < 2.0, (translation.max(), rotation.max())
    # The first session stays where it was (its first keyframe is the anchor).
    first_rows = np.nonzero(merged.sessions == 0)[0]
    moved = np.linalg.norm(merged.poses[first_rows, :3, 3] - first.poses[:, :3, 3], axis=1)
    assert moved[0] < 1e-6 and moved.max() < 0.2
    # The merged database relocalizes like any map: its default recognizer is searchable.
    assert len(merged.recognizers[merged.default_recognizer].search_index()) == len(merged)


def test_scan_window_keeps_the_input_s_indices(real_data: Path) -> None:
    """--start/--stop/--step (map build, map relocalize) on a real KITTI scan folder."""
    from slam.errors import InputError
    from slam.io import open_source
    from slam.io.source import ScanWindow

    source = open_source(real_data / "kitti00_frames" / "consecutive")
    assert len(source) == 6
    window = ScanWindow(source, start=1, stop=6, step=2)
    assert len(window) == 3 and [scan.index for scan in window] == [1, 3, 5]
    assert [scan.index for scan in ScanWindow(source, start=4)] == [4, 5]
    with pytest.raises(InputError, match="empty"):
        ScanWindow(source, start=3, stop=3)
    with pytest.raises(InputError, match="no scan in the range"):
        list(ScanWindow(source, start=10))
