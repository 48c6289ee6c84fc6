"""A seeded sample of the fuzz campaign (benchmarks/fuzz_inputs.py): broken inputs of every
kind end in usable scans (with a warning where something was skipped) or one `error:` line,
never a traceback, a hang or unbounded memory."""

from __future__ import annotations

import importlib.util
import json
import random
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from conftest import run_map

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "fuzz_inputs.py"
CLEAN = {"ok", "ok-warned", "error"}


@pytest.fixture(scope="module")
def fuzz():
    spec = importlib.util.spec_from_file_location("fuzz_inputs", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_inputs"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def bases(fuzz, tmp_path_factory: pytest.TempPathFactory):
    """The campaign's unbroken inputs of every kind (six thinned real scans each)."""
    return fuzz.Bases(tmp_path_factory.mktemp("fuzz") / "base")


def test_a_hundred_broken_inputs_of_every_kind_read_cleanly(tmp_path: Path) -> None:
    """The readers on 104 seeded cases (13 of each input kind, byte- and message-level), in a
    process limited to 4 GiB of address space, each case under a 60 s alarm."""
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--mode", "reader", "--cases", "104", "--seed", "11",
         "--out", str(tmp_path), "--memory-gib", "4"],
        capture_output=True, text=True, timeout=600, cwd=REPO,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    records = [json.loads(line) for line in (tmp_path / "results-reader-seed11.jsonl").read_text().splitlines()]
    assert len(records) == 104
    outcomes = Counter(r["outcome"] for r in records)
    bad = [f"{r['case']}: {r['outcome']}: {r['detail'][-300:]}" for r in records if r["outcome"] not in CLEAN | {"skipped"}]
    assert not bad, "\n".join(bad)
    assert outcomes["skipped"] <= 2  # mutations the writer itself cannot write
    # Both ends are exercised: inputs that keep usable scans and inputs that are refused.
    assert outcomes["ok-warned"] >= 10 and outcomes["error"] >= 10 and outcomes["ok"] >= 10
    per_kind = Counter(r["kind"] for r in records)
    assert set(per_kind) == {"rosbag2-mcap", "rosbag2-sqlite3", "mcap-ros2", "mcap-ros1", "ros1-bag", "kitti", "pcd", "ply"}


@pytest.mark.parametrize(
    ("kind", "mutation", "expected"),
    [
        ("mcap-ros2", "bytes:repeat-block", {"ok-warned", "error"}),  # was a MemoryError
        ("ros1-bag", "empty-all", {"error"}),
    ],
)
def test_map_build_on_broken_bags(fuzz, bases, tmp_path: Path, kind: str, mutation: str, expected: set[str]) -> None:
    """The whole command in a subprocess under RLIMIT_AS, classified like the campaign."""
    record = fuzz.run_case(fuzz.Case(0, kind, mutation, seed=5), bases, tmp_path / "cases", memory_gib=4, keep=False)
    assert record["outcome"] in expected, record


def test_skipped_stamps_are_told_on_stderr_and_in_the_summary(fuzz, bases, tmp_path: Path) -> None:
    """Stamps that do not increase (all equal was a ValueError from the trajectory's slerp)."""
    entries, _ = fuzz.message_mutations()["stamps-decreasing"](list(bases.scans), random.Random(0))
    bag = fuzz.write_messages(tmp_path / "in", "rosbag2-mcap", entries)
    out = tmp_path / "out"
    result = run_map("build", str(bag), "--out", str(out), "--no-report")
    assert result.returncode == 0, result.stderr
    warnings = json.loads((out / "summary.json").read_text())["warnings"]
    (stamps,) = [w for w in warnings if "stamps" in w]
    assert stamps.startswith(f"{fuzz.BASE_SCANS - 1} of {fuzz.BASE_SCANS} messages")
    assert "warning:" in result.stderr and "decreasing stamps" in " ".join(result.stderr.split())


def test_broken_trajectories_and_config_files_are_one_line_errors(fuzz, tmp_path: Path) -> None:
    """`map eval-trajectory`'s and `--config`'s readers, in process, on every mutation."""
    from pipelines.eval_trajectory import evaluate_files
    from slam.config import load_config
    from slam.errors import LoopmapError

    outcomes: Counter = Counter()

    def attempt(call, *args, **kwargs) -> None:
        try:
            call(*args, **kwargs)
            outcomes["ok"] += 1
        except LoopmapError as error:
            assert str(error) and "\n" not in str(error)
            outcomes["error"] += 1

    estimate, truth = tmp_path / "estimate.txt", tmp_path / "truth.txt"
    for mutation in fuzz.OTHER_MUTATIONS["eval-trajectory"]:
        for seed in range(3):
            rng = random.Random(seed)
            estimate.write_text(fuzz._broken_trajectory(rng, mutation), encoding="latin-1")
            truth.write_text("\n".join(fuzz._tum_lines(rng)) + "\n")
            attempt(evaluate_files, estimate, truth, align="se3", tolerance_s=0.02)
            attempt(evaluate_files, truth, estimate, align="sim3", tolerance_s=0.02)
    config = tmp_path / "config.yaml"
    for mutation in fuzz.OTHER_MUTATIONS["config"]:
        config.unlink(missing_ok=True)
        if mutation != "missing-file":
            config.write_text(fuzz._broken_yaml(random.Random(1), mutation), encoding="latin-1")
        attempt(load_config, str(config), {})
    config.write_text(f"preset: {config}\n")  # a preset chain that loops
    attempt(load_config, str(config), {})
    assert outcomes["error"] >= 40 and outcomes["ok"] >= 10
