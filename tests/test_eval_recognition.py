"""`map eval-recognition` and `map calibrate-layers`: the metrics on constructed cases, and
both commands end to end on a small simulated orchard (same-session protocol)."""

from __future__ import annotations

import csv
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import ahead, run_map

from pipelines.eval_recognition import (
    max_recall_at_full_precision,
    parse_recognizer_spec,
    precision_recall_curve,
    recall_at_n,
)

EXCLUDE_WINDOW_S = 15.0


# -- metrics on cases with known answers -----------------------------------------------
def test_recall_at_n_counts_only_queries_with_a_true_match() -> None:
    inf = np.inf
    errors = np.array([
        [0.5, 9.0, 9.0],  # correct at rank 1
        [9.0, 1.2, 9.0],  # correct at rank 2
        [9.0, 9.0, 1.5],  # correct at rank 3 (the radius is inclusive)
        [9.0, 9.0, 9.0],  # never
        [9.0, inf, inf],  # no true match in the database: not counted
    ])
    has_match = np.array([True, True, True, True, False])
    recall = recall_at_n(errors, has_match, n_values=(1, 2, 3), radius=1.5)
    assert recall == {1: 0.25, 2: 0.5, 3: 0.75}
    assert recall_at_n(errors, np.zeros(5, bool), n_values=(1,)) == {1: None}


def test_precision_recall_and_max_recall_at_full_precision() -> None:
    # Sorted by distance: T T F T, then a tie (T, F) and a query with no candidate.
    distance = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.5, np.inf])
    correct = np.array([True, True, False, True, True, False, False])
    precision, recall, thresholds = precision_recall_curve(distance, correct, positives=5)
    assert np.allclose(thresholds, [0.1, 0.2, 0.3, 0.4, 0.5])
    assert np.allclose(precision, [1, 1, 2 / 3, 3 / 4, 4 / 6])
    assert np.allclose(recall, [0.2, 0.4, 0.4, 0.6, 0.8])
    assert max_recall_at_full_precision(precision, recall) == pytest.approx(0.4)
    # A first detection that is false leaves no perfect threshold.
    p, r, _ = precision_recall_curve(np.array([0.1, 0.2]), np.array([False, True]), positives=2)
    assert max_recall_at_full_precision(p, r) == 0.0


def test_recognizer_specs() -> None:
    spec = parse_recognizer_spec("mscd:variant=effective,layers=[1, 2,3],layers_file=a.yaml,label=mine")
    assert (spec.name, spec.label) == ("mscd", "mine")
    assert spec.options == {"variant": "effective", "layers": [1, 2, 3], "layers_file": "a.yaml"}
    assert parse_recognizer_spec("scan-context").label == "scan-context"
    assert parse_recognizer_spec("cylindrical-gabor:sequence_length=2").options == {"sequence_length": 2}


# -- end to end ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_orchard(orchard_sim: Path) -> Path:
    """Two cruises over two rows of 16 m: every aisle is revisited 0.3 m aside (the
    session-wide simulation, conftest.py)."""
    return orchard_sim


@ahead("orchard_sim")
def layers_file(folder: Path, orchard_sim: Path) -> Path:
    """`map calibrate-layers` of the orchard (400 triplets)."""
    out = folder / "layers.yaml"
    result = run_map(
        "calibrate-layers", str(orchard_sim / "bag"), "--poses", str(orchard_sim / "ground_truth.tum"),
        "--out", str(out), "--config", "orchard", "--triplets", "400", "--quiet",
    )
    assert result.returncode == 0, result.stderr
    assert "layer" in result.stdout
    return out


@ahead("orchard_sim", "layers_file")
def evaluation(folder: Path, orchard_sim: Path, layers_file: Path) -> Path:
    """`map eval-recognition` of the orchard against itself, with MSCD on the calibrated layers."""
    out = folder / "eval"
    bag, poses = str(orchard_sim / "bag"), str(orchard_sim / "ground_truth.tum")
    result = run_map(
        "eval-recognition", "--db", bag, "--db-poses", poses, "--query", bag, "--query-poses", poses,
        "--recognizer", "scan-context",
        "--recognizer", f"mscd:layers_file={layers_file},label=mscd-effective",
        "--recognizer", "cylindrical-gabor:columns=120,rows=60,sequence_length=2,sequence_stride=3,label=cg-seq",
        "--config", "orchard", "--exclude-window", str(EXCLUDE_WINDOW_S), "--out", str(out), "--quiet",
    )
    assert result.returncode == 0, result.stderr
    assert "scan-context" in result.stdout and "R@1" in result.stdout
    return out


@pytest.mark.slow
def test_places_at_reference_poses(small_orchard: Path, tmp_path: Path) -> None:
    """Places take the file's poses (moved to the simulated world frame); scans in a gap of
    the pose file are skipped and counted."""
    from pipelines.places import PlaceSampler, read_reference_poses
    from slam.config import load_config
    from slam.trajectory import read_tum, write_tum

    stamps, poses = read_tum(small_orchard / "ground_truth.tum")
    reference = read_reference_poses(small_orchard / "ground_truth.tum")
    first = np.array(json.loads((small_orchard / "world.json").read_text())["first_scan_world_pose"])
    assert np.allclose(reference.poses[0], first) and np.allclose(reference.poses[10], first @ poses[10])
    # Drop the poses of scans 200..299 (a 10 s gap).
    gapped = tmp_path / "ground_truth.tum"  # no world.json beside it: the file's own frame
    keep = np.r_[0:200, 300:len(stamps)]
    write_tum(gapped, stamps[keep], poses[keep])
    sampler = PlaceSampler(small_orchard / "bag", read_reference_poses(gapped), load_config("orchard"))
    samples = list(sampler)
    assert sampler.counts.outside_poses == 100
    assert sampler.counts.used == len(stamps) - 100 and sampler.counts.keyframes == len(samples) > 50
    for sample in samples:
        # TUM text rounds stamps by ~0.2 us: the pose of the nearest stamp.
        nearest = int(np.argmin(np.abs(stamps - sample.stamp_ns)))
        assert abs(stamps[nearest] - sample.stamp_ns) < 1000
        assert np.allclose(sample.pose, poses[nearest], atol=1e-6)
        assert not 200 <= nearest < 300
        assert len(sample.place.points) > 1000


@pytest.mark.slow
def test_calibrated_layers_file_is_what_mscd_reads(layers_file: Path, small_orchard: Path) -> None:
    import yaml

    from descriptors import make_recognizer
    from slam.types import Place

    data = yaml.safe_load(layers_file.read_text())
    assert data["recognizer"] == "mscd" and data["triplets"] == 400
    assert len(data["per_layer"]) == 8
    chosen = data["layers"]
    assert 1 <= len(chosen) < 8
    # The top layer (above the 6 m height range's trees) is empty everywhere: never useful.
    assert 7 not in chosen
    recognizer = make_recognizer("mscd", {"layers_file": str(layers_file)})
    cloud = np.random.default_rng(0).uniform([-20, -20, -1], [20, 20, 4], size=(20000, 3))
    assert recognizer.describe(Place(0, 0, cloud)).shape == (len(chosen), 20, 60)


@pytest.mark.slow
def test_same_session_results(evaluation: Path) -> None:
    results = json.loads((evaluation / "recognition.json").read_text())
    assert set(results) == {"scan-context", "mscd-effective", "cg-seq"}
    for label, entry in results.items():
        for key in ("recall@1", "recall@5", "recall@20", "max_recall_at_precision_1"):
            assert 0.0 <= entry[key] <= 1.0, (label, key)
        assert entry["recall@1"] <= entry["recall@5"] <= entry["recall@20"]
        assert entry["max_recall_at_precision_1"] <= entry["recall@1"] + 1e-9
        assert entry["descriptor_ms"] > 0 and entry["query_ms"] > 0
        assert entry["db_places"] == entry["query_places"] > 50
        assert 0 < entry["queries_with_true_match"] <= entry["query_places"]
    # The second cruise drives every aisle again 0.3 m aside: the height-based polar
    # descriptors find nearly all of it (0.97 measured for Scan Context).
    assert results["scan-context"]["recall@1"] >= 0.8
    assert results["mscd-effective"]["recall@1"] >= 0.8
    assert (evaluation / "pr_curve.png").stat().st_size > 10_000
    protocol = json.loads((evaluation / "protocol.json").read_text())
    assert protocol["same_session"] and protocol["exclude_window_s"] == EXCLUDE_WINDOW_S
    assert protocol["db_pose_frame"].startswith("simulated world")


@pytest.mark.slow
def test_same_session_never_retrieves_its_own_time_window(evaluation: Path) -> None:
    with open(evaluation / "queries.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * json.loads((evaluation / "protocol.json").read_text())["query_places"]
    gaps = [abs(float(r["query_stamp"]) - float(r["top1_stamp"])) for r in rows if r["top1"] != "-1"]
    assert gaps and min(gaps) >= EXCLUDE_WINDOW_S
    # Correct means within 1.5 m of the query's true position, and only revisits can be.
    for row in rows:
        if row["top1_correct"] == "1":
            assert float(row["top1_error_m"]) <= 1.5 and row["has_true_match"] == "1"


# -- bad input ----------------------------------------------------------------------------
def _eval_args(bag: Path, poses: Path, out: Path, *extra: str) -> list[str]:
    return ["eval-recognition", "--db", str(bag), "--db-poses", str(poses), "--query", str(bag),
            "--query-poses", str(poses), "--out", str(out), "--quiet", *extra]


def _one_line_error(result: subprocess.CompletedProcess, *words: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), result.stderr
    for word in words:
        assert word in lines[0], lines[0]


@pytest.mark.slow
def test_missing_poses_file(small_orchard: Path, tmp_path: Path) -> None:
    result = run_map(*_eval_args(small_orchard / "bag", tmp_path / "none.tum", tmp_path / "out", "-r", "scan-context"))
    _one_line_error(result, "not found")
    result = run_map("calibrate-layers", str(small_orchard / "bag"), "--poses", str(tmp_path / "none.tum"),
                     "--out", str(tmp_path / "layers.yaml"))
    _one_line_error(result, "not found")
    assert not (tmp_path / "out").exists() and not (tmp_path / "layers.yaml").exists()


@pytest.mark.slow
def test_poses_that_do_not_overlap_the_bag(small_orchard: Path, tmp_path: Path) -> None:
    from slam.trajectory import read_tum, write_tum

    stamps, poses = read_tum(small_orchard / "ground_truth.tum")
    shifted = tmp_path / "elsewhere.tum"
    write_tum(shifted, stamps - 3600 * 10**9, poses)
    result = run_map(*_eval_args(small_orchard / "bag", shifted, tmp_path / "out", "-r", "scan-context"))
    _one_line_error(result, "no scan", "within the poses")
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_bad_recognizers(small_orchard: Path, tmp_path: Path) -> None:
    poses = small_orchard / "ground_truth.tum"
    result = run_map(*_eval_args(small_orchard / "bag", poses, tmp_path / "a", "-r", "no-such-thing"))
    _one_line_error(result, "unknown recognizer")
    result = run_map(*_eval_args(small_orchard / "bag", poses, tmp_path / "b", "-r", "mscd:wrong_option=1"))
    _one_line_error(result, "mscd")
    result = run_map(*_eval_args(small_orchard / "bag", poses, tmp_path / "c", "-r", "scan-context", "-r", "scan-context"))
    _one_line_error(result, "label")
